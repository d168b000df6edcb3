"""A small convolutional image encoder for low-resolution simulation policies (`vision.kind="conv"`).

At 64 px a ViT with 16 px patches sees a 4 x 4 grid: a gripper, a block and a bin edge share one
patch, and the block is a fraction of it (docs/sim_policy.md measures what that costs). This
encoder keeps a finer grid for the denoiser to attend to: a `patch_size` patchify (a reshape and a
linear map: XLA:CPU runs strided convolutions on 3-channel full-resolution images many times
slower than a matmul), then one stage per further entry of `conv_channels` (a stride-2 conv 3x3
-> GroupNorm -> GELU, and a residual conv 3x3 -> GroupNorm -> GELU); with the defaults a 64 px
frame becomes an 8 x 8 grid of tokens. A linear map to `width`, a learned positional embedding
per grid cell, a LayerNorm. GroupNorm, not BatchNorm, as Diffusion Policy's ResNets use it: no
batch statistics, so training and sampling see the same function.

With `keypoints` K > 0, one more token: a 1x1 conv to K maps of one level (`keypoint_level`: the
patchify's finer map, or a stage's), a softmax over each map's cells and the expected (x, y) of
each (a spatial softmax), the 2K coordinates mapped linearly to `width`. A grid token says what
is in a cell; the keypoints say where, as numbers that move smoothly when an object moves between
cells (docs/sim_policy.md).

Names: B frames, H = W = image size, G grid side, C channels, D width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Float32, UInt8

from controlvla_jax.models.attention import default_init
from controlvla_jax.models.config import VisionConfig

normal = default_init  # normal(0.02), defined once in attention.py


def _groups(channels: int) -> int:
  return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class ConvStage(nnx.Module):
  """[B, H, W, C_in] -> [B, H/2, W/2, C_out]: a strided conv, then a residual conv."""

  def __init__(self, c_in: int, c_out: int, *, rngs: nnx.Rngs, dtype=jnp.float32):
    self.down = nnx.Conv(
      c_in, c_out, kernel_size=(3, 3), strides=(2, 2), padding="SAME", dtype=dtype, rngs=rngs
    )
    self.norm1 = nnx.GroupNorm(c_out, num_groups=_groups(c_out), rngs=rngs)
    self.conv = nnx.Conv(c_out, c_out, kernel_size=(3, 3), padding="SAME", dtype=dtype, rngs=rngs)
    self.norm2 = nnx.GroupNorm(c_out, num_groups=_groups(c_out), rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = jax.nn.gelu(self.norm1(self.down(x)))
    return x + jax.nn.gelu(self.norm2(self.conv(x)))


class ConvEncoder(nnx.Module):
  """uint8 images [..., H, W, 3] -> float32 tokens [..., G*G, D], one per grid cell."""

  def __init__(self, cfg: VisionConfig, *, rngs: nnx.Rngs, dtype=jnp.float32):
    p, channels = cfg.patch_size, cfg.conv_channels
    grid = cfg.image_size // (p * 2 ** (len(channels) - 1))
    if grid * p * 2 ** (len(channels) - 1) != cfg.image_size:
      raise ValueError(
        f"image_size {cfg.image_size} is not divisible by patch_size {p} x 2^{len(channels) - 1}"
      )
    self.cfg = cfg
    self.patchify = nnx.Linear(p * p * 3, channels[0], kernel_init=normal, dtype=dtype, rngs=rngs)
    self.stages = nnx.List(
      [
        ConvStage(a, b, rngs=rngs, dtype=dtype)
        for a, b in zip(channels[:-1], channels[1:], strict=True)
      ]
    )
    self.proj = nnx.Linear(channels[-1], cfg.width, kernel_init=normal, dtype=dtype, rngs=rngs)
    self.pos_embedding = nnx.Param(normal(rngs.params(), (grid * grid, cfg.width), jnp.float32))
    self.norm = nnx.LayerNorm(cfg.width, rngs=rngs)
    if cfg.keypoints:
      k, level = cfg.keypoints, cfg.keypoint_level % len(channels)
      self.keypoint_maps = nnx.Linear(
        channels[level], k, kernel_init=normal, dtype=dtype, rngs=rngs
      )
      self.keypoint_proj = nnx.Linear(2 * k, cfg.width, kernel_init=normal, dtype=dtype, rngs=rngs)

  def keypoints(self, x_BxSxSxC: jax.Array) -> Float32[jax.Array, "B K 2"]:
    """Spatial softmax: each of the K maps' expected (x, y) over an S x S map, in [-1, 1]."""
    b, g = x_BxSxSxC.shape[0], x_BxSxSxC.shape[1]
    logits_BxNxK = self.keypoint_maps(x_BxSxSxC.reshape(b, g * g, -1)).astype(jnp.float32)
    attention_BxNxK = jax.nn.softmax(logits_BxNxK, axis=1)
    axis = jnp.linspace(-1.0, 1.0, g)
    xy_Nx2 = jnp.stack(jnp.meshgrid(axis, axis, indexing="xy"), -1).reshape(g * g, 2)
    return jnp.einsum("bnk,nc->bkc", attention_BxNxK, xy_Nx2)

  def __call__(self, image: UInt8[jax.Array, "*lead H W 3"]) -> Float32[jax.Array, "*lead N D"]:
    s, p = self.cfg.image_size, self.cfg.patch_size
    if image.shape[-3:] != (s, s, 3):
      raise ValueError(f"expected images [..., {s}, {s}, 3], got {image.shape}")
    lead, g = image.shape[:-3], s // p
    x = image.reshape((-1, g, p, g, p, 3)).astype(jnp.float32) / 127.5 - 1.0
    x_BxGxGxC = jax.nn.gelu(
      self.patchify(jnp.einsum("bgphqc->bghpqc", x).reshape((-1, g, g, p * p * 3)))
    )
    levels = [x_BxGxGxC]
    for stage in self.stages:
      x_BxGxGxC = stage(x_BxGxGxC)
      levels.append(x_BxGxGxC)
    b = x_BxGxGxC.shape[0]
    tokens_BxNxD = (
      self.proj(x_BxGxGxC.reshape(b, -1, x_BxGxGxC.shape[-1])) + self.pos_embedding[...][None]
    )
    if self.cfg.keypoints:
      xy_BxKx2 = self.keypoints(levels[self.cfg.keypoint_level])
      keypoint_Bx1xD = self.keypoint_proj(xy_BxKx2.reshape(b, 1, -1))
      tokens_BxNxD = jnp.concatenate([tokens_BxNxD, keypoint_Bx1xD.astype(tokens_BxNxD.dtype)], 1)
    tokens_BxNxD = self.norm(tokens_BxNxD.astype(jnp.float32))  # norm statistics in f32
    return tokens_BxNxD.reshape(lead + tokens_BxNxD.shape[1:])
