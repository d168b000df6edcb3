"""The training augmentation of data/frames.py in JAX, so it runs on the accelerator (jit, batched).

The same transform, parameter for parameter: a crop of side `crop_scale` at (crop_x, crop_y),
rotated by `angle_deg` about its centre, bilinear with replicated borders, from frames already
resized to the model's size; then the colour map (brightness, contrast, saturation, hue as one
3x3 gain and a blend towards the frame's mean grey, frames._colour_map); masks follow the same
geometry with nearest-neighbour sampling straight from their own resolution, read from their
packed bits (data/packing.py). One draw per window: its T_o frames and masks share the view.
What differs from OpenCV is arithmetic only: OpenCV quantizes source coordinates to 1/32 pixel
and its weights to fixed point; here both are float32 (tests/data/test_augment_jax.py bounds the
difference and checks the parameter distribution against frames.sample_params).

Names: B windows, T frames per window, S output side, N objects, H x W mask size, Wb = ceil(W/8).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax.data import frames

_GREY = jnp.asarray(frames._GREY, jnp.float32)
_YIQ = np.asarray(frames._YIQ, np.float64)
_YIQ_INV = np.linalg.inv(_YIQ)


class Params(NamedTuple):
  """frames.Params of B windows, each field float32 [B]."""

  crop_scale: jax.Array
  crop_x: jax.Array
  crop_y: jax.Array
  angle_deg: jax.Array
  brightness: jax.Array
  contrast: jax.Array
  saturation: jax.Array
  hue: jax.Array


def sample_params(
  keys_B: jax.Array,
  crop_scale: float,
  rotation_deg: float,
  jitter: tuple[float, float, float, float],
) -> Params:
  """One draw per window from its key, from the ranges of frames.sample_params."""
  b, c, s, h = jitter
  lows = jnp.asarray(
    [0.0, 0.0, -rotation_deg, max(0.0, 1 - b), max(0.0, 1 - c), max(0.0, 1 - s), -h], jnp.float32
  )
  highs = jnp.asarray(
    [1.0 - crop_scale, 1.0 - crop_scale, rotation_deg, 1 + b, 1 + c, 1 + s, h], jnp.float32
  )
  u_Bx7 = jax.vmap(lambda k: jax.random.uniform(k, (7,), jnp.float32))(keys_B)
  v = lows[None] + u_Bx7 * (highs - lows)[None]
  scale = jnp.full(v.shape[:1], crop_scale, jnp.float32)
  return Params(scale, *(v[:, i] for i in range(7)))


def eval_params(batch: int, crop_scale: float) -> Params:
  """frames.eval_params for B windows: the centred crop, nothing else."""
  p = frames.eval_params(crop_scale)
  return Params(*(jnp.full((batch,), float(getattr(p, f)), jnp.float32) for f in Params._fields))


def from_host(params: list[frames.Params]) -> Params:
  """frames.Params of B windows (e.g. drawn by the host pipeline) as a batched Params."""
  return Params(
    *(jnp.asarray([getattr(p, f) for p in params], jnp.float32) for f in Params._fields)
  )


def affine(size: int, p: Params) -> jax.Array:
  """[B, 2, 3] maps from output pixel centres to input pixel centres (frames._affine)."""
  side = p.crop_scale * size
  cx = p.crop_x * size + side / 2 - 0.5
  cy = p.crop_y * size + side / 2 - 0.5
  a = jnp.deg2rad(p.angle_deg)
  k = side / size
  A = k[:, None, None] * jnp.stack(
    [jnp.stack([jnp.cos(a), -jnp.sin(a)], -1), jnp.stack([jnp.sin(a), jnp.cos(a)], -1)], -2
  )
  mid = (size - 1) / 2
  t = jnp.stack([cx, cy], -1) - mid * A.sum(-1)
  return jnp.concatenate([A, t[..., None]], -1)


def colour_map(p: Params) -> tuple[jax.Array, jax.Array]:
  """(gain [B, 3, 3], blend [B]) of frames._colour_map: x -> gain x + blend * mean grey."""
  s = p.saturation[:, None, None]
  sat = s * jnp.eye(3)[None] + (1 - s) * jnp.outer(jnp.ones(3), _GREY)[None]
  a = 2 * jnp.pi * p.hue
  zero, one = jnp.zeros_like(a), jnp.ones_like(a)
  rot = jnp.stack(
    [
      jnp.stack([one, zero, zero], -1),
      jnp.stack([zero, jnp.cos(a), -jnp.sin(a)], -1),
      jnp.stack([zero, jnp.sin(a), jnp.cos(a)], -1),
    ],
    -2,
  )
  hue = jnp.einsum(
    "ij,bjk,kl->bil", jnp.asarray(_YIQ_INV, jnp.float32), rot, jnp.asarray(_YIQ, jnp.float32)
  )
  gain = (p.contrast * p.brightness)[:, None, None] * hue @ sat
  return gain, (1 - p.contrast) * p.brightness


def _grid(size: int, M_Bx2x3: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Source coordinates (x, y), each [B, S, S], of every output pixel centre."""
  j, i = jnp.meshgrid(jnp.arange(size, dtype=jnp.float32), jnp.arange(size, dtype=jnp.float32))
  M = M_Bx2x3[:, :, :, None, None]
  x = M[:, 0, 0] * j[None] + M[:, 0, 1] * i[None] + M[:, 0, 2]
  y = M[:, 1, 0] * j[None] + M[:, 1, 1] * i[None] + M[:, 1, 2]
  return x, y


def warp_images(images_BxTxSxSx3: jax.Array, M_Bx2x3: jax.Array) -> jax.Array:
  """Bilinear warp with replicated borders, rounded to uint8 levels: float32 [B, T, S, S, 3]."""
  size = images_BxTxSxSx3.shape[2]
  x, y = _grid(size, M_Bx2x3)
  x0, y0 = jnp.floor(x), jnp.floor(y)
  fx, fy = (x - x0)[:, None, ..., None], (y - y0)[:, None, ..., None]
  clip = lambda v: jnp.clip(v, 0, size - 1).astype(jnp.int32)
  xa, xb, ya, yb = clip(x0), clip(x0 + 1), clip(y0), clip(y0 + 1)

  def tap(yy, xx):  # [B, T, S, S, 3] from per-window pixel indices [B, S, S]
    return jax.vmap(lambda im, r, c: im[:, r, c])(images_BxTxSxSx3, yy, xx).astype(jnp.float32)

  top = tap(ya, xa) * (1 - fx) + tap(ya, xb) * fx
  bottom = tap(yb, xa) * (1 - fx) + tap(yb, xb) * fx
  return jnp.clip(jnp.round(top * (1 - fy) + bottom * fy), 0, 255)


def colour(x_BxTxSxSx3: jax.Array, p: Params) -> jax.Array:
  """The colour jitter of warped frames (uint8 levels as float32) -> uint8."""
  gain, blend = colour_map(p)
  grey_BxT = x_BxTxSxSx3.mean((2, 3)) @ _GREY
  # a 3x3 map per window as three multiply-adds per pixel: one elementwise pass, where a
  # batched [S*S, 3] x [3, 3] matmul was 3x slower on XLA:CPU
  g = gain[:, None, None, None]  # [B, 1, 1, 1, 3, 3]
  x = x_BxTxSxSx3
  y = jnp.stack(
    [
      x[..., 0] * g[..., d, 0] + x[..., 1] * g[..., d, 1] + x[..., 2] * g[..., d, 2]
      for d in range(3)
    ],
    -1,
  )
  y = y + (blend[:, None] * grey_BxT)[:, :, None, None, None]
  return jnp.clip(jnp.round(y), 0, 255).astype(jnp.uint8)


def warp_masks(bits_BxTxNxHxWb: jax.Array, width: int, size: int, M_Bx2x3: jax.Array) -> jax.Array:
  """Nearest-neighbour warp of packed masks from their H x W resolution: uint8 [B, T, N, S, S]."""
  h = bits_BxTxNxHxWb.shape[-2]
  sx, sy = width / size, h / size  # the S x S view's pixel centres -> the mask's (frames._masks)
  scale = jnp.asarray([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5]], jnp.float32)
  M3 = jnp.concatenate(
    [M_Bx2x3, jnp.broadcast_to(jnp.asarray([[0.0, 0.0, 1.0]]), (M_Bx2x3.shape[0], 1, 3))], 1
  )
  x, y = _grid(size, jnp.einsum("ij,bjk->bik", scale, M3))
  col = jnp.clip(jnp.floor(x + 0.5), 0, width - 1).astype(jnp.int32)
  row = jnp.clip(jnp.floor(y + 0.5), 0, h - 1).astype(jnp.int32)
  byte = jax.vmap(lambda m, r, c: m[:, :, r, c >> 3])(bits_BxTxNxHxWb, row, col)
  shift = (7 - (col & 7)).astype(jnp.uint8)[:, None, None]
  return (byte >> shift) & jnp.uint8(1)


def transform(images_BxTxSxSx3: jax.Array, mask_bits, mask_width: int | None, p: Params):
  """Crop + rotate + colour of B windows of resized frames, masks alike.

  Args:
    images_BxTxSxSx3: uint8 frames at the model's size (resized as frames.transform does first).
    mask_bits: uint8 [B, T, N, H, Wb] packed masks, or None.
    mask_width: W of the packed masks.
    p: one Params row per window.
  Returns:
    (uint8 [B, T, S, S, 3], uint8 [B, T, N, S, S] or None)
  """
  size = images_BxTxSxSx3.shape[2]
  M = affine(size, p)
  image = colour(warp_images(images_BxTxSxSx3, M), p)
  masks = None if mask_bits is None else warp_masks(mask_bits, mask_width, size, M)
  return image, masks
