"""Object tokens from the current frame's masks: a position token and a shape token per object.

As the released `OCObsEncoder` (ObjectCentricPool2d + GrayScaleFeatureExtractor, one of each
per object, tokens in the order [pos_0, shape_0, pos_1, shape_1, ...]):
  position token: the mask centroid, truncated to the pixel grid, looked up in a fixed 2-D sine
    table (x in the first half of the width, y in the second, sin/cos interleaved) plus the
    object's learned embedding; an empty mask takes the object's learned "empty" embedding.
  shape token: the mask's bounding-box crop (the released box: rows/cols [min, max), widened to
    two pixels when it is one) resized bilinearly to C x C (half-pixel centres, no antialiasing:
    torchvision 0.16's tensor Resize, which the released pins imply), then the object's own
    small CNN: conv3x3 -> norm -> ReLU -> maxpool 2, twice (16 then 64 channels), global max
    pool, linear to the width, plus the box size in the same 2-D sine table. An empty mask is
    the released 1 x 1 crop at the corner (zeros), not a learned embedding.
  norm: GroupNorm (`norm="group"`, `norm_groups` groups, eps 1e-5), which needs no batch
    statistics, where the released code has BatchNorm2d; `norm="none"` is what an imported
    released checkpoint uses, its BatchNorm's evaluation-mode affine folded into the conv.

Names: B batch, N objects, S mask side, C crop side, D width, M = B * N masks.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from controlvla_jax.models.config import ObjectEncoderConfig

NORMS = ("group", "none")


def sine_2d(x: jax.Array, y: jax.Array, dim: int) -> jax.Array:
  """The released `generate_2d_positional_embedding` at integer positions: [...] x2 -> [..., dim].

  Channel 2i of the first half is sin(x f_i), 2i+1 cos(x f_i); the second half the same of y;
  f_i = 10000^(-2i / (dim/2)).
  """
  if dim % 4:
    raise ValueError(f"the 2-D sine table needs a width divisible by 4, got {dim}")
  half = dim // 2
  freqs = jnp.exp(
    jnp.arange(0, half, 2, dtype=jnp.float32) * jnp.float32(-math.log(10000.0) / half)
  )

  def one(p):
    angles = p.astype(jnp.float32)[..., None] * freqs.reshape((1,) * p.ndim + (-1,))
    return jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-1).reshape(p.shape + (half,))

  return jnp.concatenate([one(x), one(y)], axis=-1)


def mask_geometry(masks_MxSxS: jax.Array):
  """Centroid, crop box and emptiness of binary masks [M, H, W], as the released encoder has them.

  Returns:
    centroid_Mx2 int32 (y, x): the mean pixel, truncated (0 for an empty mask);
    box_Mx4 int32 (y0, x0, y1, x1), rows [y0, y1) and cols [x0, x1) of the crop: the mask's first
      and last row/col, widened by one on each side (clipped to the image) where they coincide;
      (0, 0, 1, 1) for an empty mask;
    empty_M bool.
  """
  m = (masks_MxSxS > 0).astype(jnp.float32)
  h, w = m.shape[-2:]
  area = m.sum((-2, -1))
  empty = area == 0
  cy = jnp.einsum("myx,y->m", m, jnp.arange(h, dtype=jnp.float32)) / jnp.maximum(area, 1.0)
  cx = jnp.einsum("myx,x->m", m, jnp.arange(w, dtype=jnp.float32)) / jnp.maximum(area, 1.0)
  centroid = jnp.where(empty[:, None], 0, jnp.stack([cy, cx], -1).astype(jnp.int32))

  def extent(v, size):
    lo = jnp.argmax(v, axis=-1)
    hi = size - 1 - jnp.argmax(v[..., ::-1], axis=-1)
    line = lo == hi
    lo = jnp.where(line, jnp.maximum(lo - 1, 0), lo)
    hi = jnp.where(line, jnp.minimum(hi + 1, size), hi)
    return jnp.where(empty, 0, lo), jnp.where(empty, 1, hi)

  y0, y1 = extent(m.max(-1) > 0, h)
  x0, x1 = extent(m.max(-2) > 0, w)
  return centroid, jnp.stack([y0, x0, y1, x1], -1).astype(jnp.int32), empty


def _resize_weights(start, stop, size: int, out: int) -> jax.Array:
  """[out, size] bilinear weights that resize pixels [start, stop) to `out` samples, as
  torch's upsample_bilinear2d (align_corners=False): source = max((i + 0.5) s - 0.5, 0)."""
  n = stop - start
  scale = n.astype(jnp.float32) / out
  src = jnp.maximum((jnp.arange(out, dtype=jnp.float32) + 0.5) * scale - 0.5, 0.0)
  i0 = src.astype(jnp.int32)
  i1 = i0 + (i0 < n - 1).astype(jnp.int32)
  l1 = src - i0.astype(jnp.float32)
  hot = lambda i: jax.nn.one_hot(start + i, size, dtype=jnp.float32)
  return (1.0 - l1)[:, None] * hot(i0) + l1[:, None] * hot(i1)


def crop_resize(mask_SxS: jax.Array, box_4: jax.Array, size: int) -> jax.Array:
  """One mask's crop box (y0, x0, y1, x1), exclusive ends, resized to size x size (vmapped)."""
  m = (mask_SxS > 0).astype(jnp.float32)
  wy = _resize_weights(box_4[0], box_4[2], m.shape[0], size)
  wx = _resize_weights(box_4[1], box_4[3], m.shape[1], size)
  return jnp.einsum("iy,yx,jx->ij", wy, m, wx)


class ShapeCNN(nnx.Module):
  """crop [M, C, C] -> [M, D]: (conv3x3 -> norm -> ReLU -> maxpool 2) x 2, global max, linear."""

  def __init__(self, cfg: ObjectEncoderConfig, width: int, *, rngs: nnx.Rngs):
    if cfg.norm not in NORMS:
      raise ValueError(f"objects.norm={cfg.norm!r}; use one of {NORMS}")
    c1, c2 = cfg.cnn_channels
    conv = lambda i, o: nnx.Conv(i, o, (3, 3), padding="SAME", rngs=rngs)
    norm = lambda c: (
      nnx.GroupNorm(c, num_groups=cfg.norm_groups, epsilon=1e-5, rngs=rngs)
      if cfg.norm == "group"
      else None
    )
    self.conv1, self.norm1 = conv(1, c1), norm(c1)
    self.conv2, self.norm2 = conv(c1, c2), norm(c2)
    self.fc = nnx.Linear(c2, width, rngs=rngs)

  def __call__(self, crops_MxCxC: jax.Array) -> jax.Array:
    h = crops_MxCxC[..., None]
    for conv, norm in ((self.conv1, self.norm1), (self.conv2, self.norm2)):
      h = conv(h)
      h = jax.nn.relu(h if norm is None else norm(h))
      m, s, _, c = h.shape
      h = h.reshape(m, s // 2, 2, s // 2, 2, c).max((2, 4))
    return self.fc(h.max((1, 2)))


class ObjectEncoder(nnx.Module):
  def __init__(self, cfg: ObjectEncoderConfig, width: int, *, rngs: nnx.Rngs):
    self.cfg, self.width = cfg, width
    # std 1: the released per-object embeddings keep their torch.randn init.
    embed = nnx.initializers.normal(1.0)
    self.object_embed = nnx.Param(embed(rngs.params(), (cfg.num_objects, width)))
    self.empty_embed = nnx.Param(embed(rngs.params(), (cfg.num_objects, width)))
    self.shape_cnns = nnx.List([ShapeCNN(cfg, width, rngs=rngs) for _ in range(cfg.num_objects)])

  def __call__(self, masks_BxNxSxS: jax.Array) -> jax.Array:
    """uint8 masks [B, N, S, S] of one frame -> tokens [B, N * 2, D], (position, shape) per object."""
    b, n, s, _ = masks_BxNxSxS.shape
    if n != self.cfg.num_objects:
      raise ValueError(f"expected {self.cfg.num_objects} object masks, got {n}")
    flat = masks_BxNxSxS.reshape(b * n, s, s)
    centroid, box, empty = mask_geometry(flat)
    pos = sine_2d(centroid[:, 1], centroid[:, 0], self.width).reshape(b, n, self.width)
    pos = jnp.where(empty.reshape(b, n, 1), self.empty_embed[None], pos + self.object_embed[None])
    crops = jax.vmap(crop_resize, in_axes=(0, 0, None))(flat, box, self.cfg.crop_size)
    crops = crops.reshape(b, n, self.cfg.crop_size, self.cfg.crop_size)
    features = jnp.stack([cnn(crops[:, k]) for k, cnn in enumerate(self.shape_cnns)], axis=1)
    size = sine_2d(box[:, 3] - box[:, 1], box[:, 2] - box[:, 0], self.width).reshape(
      b, n, self.width
    )
    shape_tok = features + size
    return jnp.stack([pos, shape_tok], axis=2).reshape(b, n * 2, self.width)
