"""The msgpack wire format: arrays anywhere survive a round trip; malformed array maps do not."""

import msgpack
import numpy as np
import pytest

from controlvla_client import wire


def _map(a: np.ndarray, **override) -> dict:
  m = {"__ndarray__": True, "data": a.tobytes(), "dtype": a.dtype.str, "shape": list(a.shape)}
  return {**m, **override}


def _raw(obj) -> bytes:
  return msgpack.packb(obj, use_bin_type=True)


def test_arrays_anywhere_round_trip_with_dtype_and_shape():
  r = np.random.default_rng(0)
  message = {
    "a": r.integers(0, 256, (2, 5, 4, 3), dtype=np.uint8),
    "nested": {"list": [np.arange(6, dtype=np.int64).reshape(2, 3), "text", 1.5, None]},
    "empty": np.zeros((0, 3), np.float32),
    "flags": np.array([True, False]),
    "scalar": np.float32(2.5),
    "strided": np.arange(20, dtype=np.float64)[::3],
  }
  out = wire.unpack(wire.pack(message))
  for key in ("a", "empty", "flags", "strided"):
    assert out[key].dtype == message[key].dtype and out[key].shape == message[key].shape
    np.testing.assert_array_equal(out[key], message[key])
  np.testing.assert_array_equal(out["nested"]["list"][0], message["nested"]["list"][0])
  assert out["nested"]["list"][1:] == ["text", 1.5, None] and out["scalar"] == 2.5


def test_the_map_layout_is_exactly_the_documented_one():
  packed = msgpack.unpackb(wire.pack({"x": np.array([1.0, 2.0], np.float32)}), raw=False)
  assert packed == {
    "x": {
      "__ndarray__": True,
      "data": np.array([1.0, 2.0], "<f4").tobytes(),
      "dtype": "<f4",
      "shape": [2],
    }
  }
  assert msgpack.unpackb(wire.pack(np.zeros(1, np.uint8)))["dtype"] == "|u1"


def test_big_endian_arrays_decode_to_the_same_values():
  a = np.arange(5, dtype=">f4")
  out = wire.unpack(_raw(_map(a)))
  assert out.dtype.str == ">f4" and out.tolist() == [0, 1, 2, 3, 4]


def test_object_and_text_arrays_are_refused_when_packing():
  with pytest.raises(wire.WireError):
    wire.pack({"x": np.array([{"a": 1}], dtype=object)})
  with pytest.raises(wire.WireError):
    wire.pack(np.array(["a", "b"]))
  with pytest.raises(TypeError):
    wire.pack({"x": object()})


@pytest.mark.parametrize(
  "override",
  [
    {"dtype": "|O"},
    {"dtype": "O8"},
    {"dtype": "<U2"},
    {"dtype": "|V8"},
    {"dtype": "no-such"},
    {"dtype": 5},
    {"data": "not bytes"},
    {"shape": [3]},
    {"shape": [-2, -2]},
    {"shape": "2,2"},
    {"shape": [2.0, 2]},
    {"__ndarray__": 1},
    {"extra": 0},
  ],
)
def test_malformed_array_maps_are_refused(override):
  a = np.zeros((2, 2), np.float32)
  with pytest.raises(wire.WireError):
    wire.unpack(_raw({"x": _map(a, **override)}))


def test_decoded_arrays_are_read_only_views_of_the_message():
  out = wire.unpack(wire.pack(np.ones(4, np.float32)))
  with pytest.raises(ValueError):
    out[0] = 2


@pytest.mark.parametrize(
  "payload",
  [
    b"",
    b"\xc1",
    b"\x92\x01",
    wire.pack({"a": 1}) + b"\x00",
    _raw(msgpack.ExtType(3, b"zz")),
    _raw({1: 2}),
  ],
)
def test_bytes_that_are_not_one_msgpack_message_raise_wire_error(payload):
  with pytest.raises(wire.WireError):
    wire.unpack(payload)
