"""Every kind of bad request gets an error reply, and the same connection keeps serving."""

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from controlvla_client import wire

MAX_MESSAGE_BYTES = 256 * 1024  # what conftest gives the servers


def _array_map(a: np.ndarray, **override) -> dict:
  m = {"__ndarray__": True, "data": a.tobytes(), "dtype": a.dtype.str, "shape": list(a.shape)}
  return {**m, **override}


def _with(obs: dict, **fields) -> dict:
  out = {**obs, **fields}
  return {k: v for k, v in out.items() if v is not None}


def _raw(request) -> bytes:
  """msgpack by hand (not through wire.pack), arrays as maps, so malformed maps get through."""
  return msgpack.packb(request, use_bin_type=True, default=_array_map)


def _cases(obs: dict) -> dict[str, tuple[bytes | str, str]]:
  """name -> (frame to send, expected error type)."""
  p = obs["proprio"]
  nan, inf = p.copy(), p.copy()
  nan[1, 2], inf[0, 0] = np.nan, np.inf
  masks255 = obs["object_masks"] * 255
  wrong_len = _array_map(p, data=p.tobytes()[:-4])
  object_dtype = _array_map(p, dtype="|O")
  text_dtype = _array_map(np.zeros(3, "<U2"))
  pack = lambda o, **kw: wire.pack({"observation": o, **kw})
  return {
    "not msgpack": (b"\xc1\xc1 not msgpack", "WireError"),
    "truncated msgpack": (wire.pack({"observation": obs})[:-10], "WireError"),
    "text frame": ("{'observation': 1}", "WireError"),
    "ext type": (_raw(msgpack.ExtType(5, b"x")), "WireError"),
    "not a map": (wire.pack([1, 2, 3]), "InvalidRequest"),
    "wrong top-level key": (wire.pack({"obs": obs}), "InvalidRequest"),
    "extra top-level key": (pack(obs, extra=1), "InvalidRequest"),
    "negative seed": (pack(obs, seed=-1), "InvalidRequest"),
    "huge seed": (pack(obs, seed=2**40), "InvalidRequest"),
    "str seed": (pack(obs, seed="7"), "InvalidRequest"),
    "observation not a map": (pack([obs]), "InvalidObservation"),
    "missing instruction": (pack(_with(obs, instruction=None)), "InvalidObservation"),
    "misspelled key": (pack(_with(obs, image=None, images=obs["image"])), "InvalidObservation"),
    "missing masks": (pack(_with(obs, object_masks=None)), "InvalidObservation"),
    "image as list": (pack(_with(obs, image=obs["image"].tolist())), "InvalidObservation"),
    "float image": (pack(_with(obs, image=obs["image"].astype(np.float32))), "InvalidObservation"),
    "float64 proprio": (pack(_with(obs, proprio=p.astype(np.float64))), "InvalidObservation"),
    "proprio dim": (pack(_with(obs, proprio=p[:, :7].copy())), "InvalidObservation"),
    "one frame": (pack(_with(obs, image=obs["image"][:1].copy())), "InvalidObservation"),
    "grey image": (pack(_with(obs, image=obs["image"][..., 0].copy())), "InvalidObservation"),
    "empty image": (pack(_with(obs, image=obs["image"][:, :0].copy())), "InvalidObservation"),
    "NaN proprio": (pack(_with(obs, proprio=nan)), "InvalidObservation"),
    "inf proprio": (pack(_with(obs, proprio=inf)), "InvalidObservation"),
    "instruction not str": (pack(_with(obs, instruction=5)), "InvalidObservation"),
    "masks 0/255": (pack(_with(obs, object_masks=masks255)), "InvalidObservation"),
    "masks other size": (
      pack(_with(obs, object_masks=obs["object_masks"][..., :32].copy())),
      "InvalidObservation",
    ),
    "array bytes short": (_raw({"observation": _with(obs, proprio=wrong_len)}), "WireError"),
    "object dtype": (_raw({"observation": _with(obs, proprio=object_dtype)}), "WireError"),
    "string dtype": (_raw({"observation": _with(obs, proprio=text_dtype)}), "WireError"),
    "unknown dtype": (
      _raw({"observation": _with(obs, proprio=_array_map(p, dtype="<q9"))}),
      "WireError",
    ),
    "array map extra key": (
      _raw({"observation": _with(obs, proprio=_array_map(p, x=1))}),
      "WireError",
    ),
    "oversized": (pack(_with(obs, pad=np.zeros(MAX_MESSAGE_BYTES, np.uint8))), "MessageTooLarge"),
  }


@pytest.fixture(scope="module")
def ws(server):
  with connect(server.url, compression=None, proxy=None, max_size=2**22) as conn:
    wire.unpack(conn.recv(timeout=10))  # metadata
    yield conn


def test_every_bad_request_gets_an_error_and_the_connection_keeps_serving(ws, make_obs):
  obs = make_obs()
  valid = wire.pack({"observation": obs, "seed": 0})
  ws.send(valid)
  expected = wire.unpack(ws.recv(timeout=10))["actions"]
  cases = _cases(obs)
  assert len(cases) >= 30
  for name, (frame, kind) in cases.items():
    ws.send(frame)
    reply = wire.unpack(ws.recv(timeout=10))
    assert set(reply) == {"error"}, name
    assert reply["error"]["type"] == kind, (name, reply["error"])
    assert isinstance(reply["error"]["message"], str) and reply["error"]["message"], name
    ws.send(valid)
    np.testing.assert_array_equal(wire.unpack(ws.recv(timeout=10))["actions"], expected, name)


def test_a_message_past_the_transport_limit_closes_only_that_connection(server, make_obs):
  with connect(server.url, compression=None, proxy=None) as conn:
    conn.recv(timeout=10)
    conn.send(b"\x00" * (2 * MAX_MESSAGE_BYTES + 1))
    with pytest.raises(ConnectionClosedError) as info:
      conn.recv(timeout=10)
    assert info.value.rcvd.code == 1009  # message too big
  with connect(server.url, compression=None, proxy=None) as conn:
    conn.recv(timeout=10)
    conn.send(wire.pack({"observation": make_obs()}))
    assert wire.unpack(conn.recv(timeout=10))["actions"].shape == (16, 10)
