"""The wire format shared by the policy server and the robot client: msgpack, no pickle.

Every message is one msgpack map. NumPy arrays, anywhere in it, travel as maps
  {"__ndarray__": True, "data": <bytes>, "dtype": <NumPy dtype str, "<f4", "|u1">, "shape": [..]}
with the bytes in C order. Only plain numeric dtypes (bool, int, uint, float, complex) cross the
wire: object, string, void and datetime dtypes are refused both ways, and a map whose byte count
is not prod(shape) * itemsize is refused, so a decoded array can never point past its buffer.

This module imports only NumPy and msgpack (the robot side must not need JAX).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ARRAY_KEYS = frozenset({"__ndarray__", "data", "dtype", "shape"})
_ALLOWED_KINDS = "biufc"  # bool, signed, unsigned, float, complex


class WireError(ValueError):
  """A message that is not valid msgpack or holds a malformed array map."""


def _check_dtype(dtype: np.dtype) -> np.dtype:
  if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
    raise WireError(f"dtype {dtype.str!r} is refused: only bool, int, uint, float, complex travel")
  return dtype


def _encode(obj: Any) -> Any:
  if isinstance(obj, np.ndarray):
    dtype = _check_dtype(obj.dtype)
    return {
      "__ndarray__": True,
      "data": np.ascontiguousarray(obj).tobytes(),
      "dtype": dtype.str,
      "shape": list(obj.shape),
    }
  if isinstance(obj, np.generic):  # NumPy scalars travel as plain msgpack numbers
    _check_dtype(obj.dtype)
    return obj.item()
  raise TypeError(f"cannot pack {type(obj).__name__}: send arrays, numbers, str, bytes, lists")


def _decode_array(m: dict) -> np.ndarray:
  """Rebuilds a (read-only) array from its map, refusing anything that does not add up."""
  if set(m) != ARRAY_KEYS or m["__ndarray__"] is not True:
    raise WireError(f"an array map has the keys {sorted(ARRAY_KEYS)}; got {sorted(map(str, m))}")
  data, dtype_str, shape = m["data"], m["dtype"], m["shape"]
  if not isinstance(data, bytes):
    raise WireError(f"array 'data' must be msgpack bin (bytes), got {type(data).__name__}")
  if not isinstance(dtype_str, str):
    raise WireError(f"array 'dtype' must be a str such as '<f4', got {type(dtype_str).__name__}")
  if not (
    isinstance(shape, list)
    and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
  ):
    raise WireError(f"array 'shape' must be a list of non-negative ints, got {shape!r}")
  try:
    dtype = np.dtype(dtype_str)
  except TypeError as e:
    raise WireError(f"unknown dtype {dtype_str!r}") from e
  _check_dtype(dtype)
  expected = math.prod(shape) * dtype.itemsize
  if expected != len(data):
    raise WireError(f"shape {shape} of dtype {dtype.str} needs {expected} bytes, got {len(data)}")
  return np.frombuffer(data, dtype).reshape(shape)


def _object_hook(m: dict) -> Any:
  return _decode_array(m) if "__ndarray__" in m else m


def _refuse_ext(code: int, data: bytes) -> Any:
  raise WireError(f"msgpack extension type {code} is not part of the wire format")


def pack(message: Any) -> bytes:
  """Serializes a message (maps, lists, str, bytes, numbers, None, NumPy arrays) to msgpack."""
  return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpack(payload: bytes) -> Any:
  """Parses one msgpack message, turning array maps back into NumPy arrays.

  Raises:
    WireError: the bytes are not one complete msgpack object, or an array map is malformed.
  """
  try:
    return msgpack.unpackb(
      payload, object_hook=_object_hook, ext_hook=_refuse_ext, raw=False, strict_map_key=True
    )
  except WireError:
    raise
  except Exception as e:  # msgpack raises a zoo of types (ExtraData, FormatError, StackError, ...)
    raise WireError(f"not a valid msgpack message: {type(e).__name__}: {e}") from e
