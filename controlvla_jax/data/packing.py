"""Object masks between the reader and the frame stage: one packed form, one pair of functions.

The reader hands out {0, 1} uint8 masks [T, N, H, W]; the episode stage packs them once (8 pixels
to a byte along W, an eighth of the bytes held in a shuffle pool) and the frame stage unpacks only
the frames of its window. Nothing else converts masks.
"""

from __future__ import annotations

import numpy as np


def pack_masks(masks_TxNxHxW: np.ndarray) -> dict:
  """{"bits": uint8 [T, N, H, ceil(W / 8)], "width": W} of {0, 1} masks (any leading axes)."""
  m = np.asarray(masks_TxNxHxW)
  return {"bits": np.packbits(m != 0, axis=-1), "width": int(m.shape[-1])}


def unpack_masks(bits: np.ndarray, width: int) -> np.ndarray:
  """uint8 {0, 1} [..., width] of `pack_masks`'s bits (any leading axes, e.g. [T_o, N, H])."""
  return np.unpackbits(bits, axis=-1, count=int(width))
