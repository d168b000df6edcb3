"""A small convolutional image encoder for low-resolution simulation policies (`vision.kind="conv"`).

At 64 px a ViT with 16 px patches sees a 4 x 4 grid: a gripper, a block and a bin edge share one
patch, and the block is a fraction of it (docs/sim_policy.md measures what that costs). This
encoder keeps a finer grid for the denoiser to attend to: `len(channels)` stride-2 stages
(conv 3x3 -> GroupNorm -> GELU, then a stride-1 conv 3x3 -> GroupNorm -> GELU, the second with a
residual), so a 64 px frame becomes an 8 x 8 grid of tokens with three stages; a linear map to
`width` and a learned positional embedding per grid cell. GroupNorm, not BatchNorm, as Diffusion
Policy's ResNets use it: no batch statistics, so training and sampling see the same function.

Names: B frames, H = W = image size, G grid side, C channels, D width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from controlvla_jax.models.config import VisionConfig

normal = nnx.initializers.normal(0.02)


def _groups(channels: int) -> int:
  return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class ConvStage(nnx.Module):
  """[B, H, W, C_in] -> [B, H/2, W/2, C_out]: a strided conv, then a residual conv."""

  def __init__(self, c_in: int, c_out: int, *, rngs: nnx.Rngs):
    self.down = nnx.Conv(c_in, c_out, kernel_size=(3, 3), strides=(2, 2), padding="SAME", rngs=rngs)
    self.norm1 = nnx.GroupNorm(c_out, num_groups=_groups(c_out), rngs=rngs)
    self.conv = nnx.Conv(c_out, c_out, kernel_size=(3, 3), padding="SAME", rngs=rngs)
    self.norm2 = nnx.GroupNorm(c_out, num_groups=_groups(c_out), rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = jax.nn.gelu(self.norm1(self.down(x)))
    return x + jax.nn.gelu(self.norm2(self.conv(x)))


class ConvEncoder(nnx.Module):
  """uint8 images [..., H, W, 3] -> float32 tokens [..., G*G, D], one per grid cell."""

  def __init__(self, cfg: VisionConfig, *, rngs: nnx.Rngs):
    grid = cfg.image_size // 2 ** len(cfg.conv_channels)
    if grid * 2 ** len(cfg.conv_channels) != cfg.image_size:
      raise ValueError(f"image_size {cfg.image_size} is not divisible by 2^{len(cfg.conv_channels)}")
    self.cfg = cfg
    widths = (3, *cfg.conv_channels)
    self.stages = nnx.List([ConvStage(a, b, rngs=rngs) for a, b in zip(widths, widths[1:],
                                                                        strict=False)])
    self.proj = nnx.Linear(widths[-1], cfg.width, kernel_init=normal, rngs=rngs)
    self.pos_embedding = nnx.Param(normal(rngs.params(), (grid * grid, cfg.width), jnp.float32))
    self.norm = nnx.LayerNorm(cfg.width, rngs=rngs)

  def __call__(self, image: jax.Array) -> jax.Array:
    s = self.cfg.image_size
    if image.shape[-3:] != (s, s, 3):
      raise ValueError(f"expected images [..., {s}, {s}, 3], got {image.shape}")
    lead = image.shape[:-3]
    x_BxHxWxC = image.reshape((-1, s, s, 3)).astype(jnp.float32) / 127.5 - 1.0
    for stage in self.stages:
      x_BxHxWxC = stage(x_BxHxWxC)
    b = x_BxHxWxC.shape[0]
    tokens_BxNxD = self.proj(x_BxHxWxC.reshape(b, -1, x_BxHxWxC.shape[-1])) + self.pos_embedding[...]
    tokens_BxNxD = self.norm(tokens_BxNxD)
    return tokens_BxNxD.reshape(lead + tokens_BxNxD.shape[1:])
