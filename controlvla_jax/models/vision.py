"""CLIP ViT image encoder (ViT-B/16 in the paper config), returning every token of each frame.

The layout is CLIP's own (OpenAI / open_clip), so pretrained weights map one to one (see
controlvla_jax/training/weights.py): a bias-free conv patch embedding, a class token, a learned
positional embedding, ln_pre, pre-LN residual blocks with quick_gelu MLPs, and ln_post, which is
applied to all tokens (open_clip's choice; OpenAI's CLIP and Hugging Face apply it to the class
token only, since they pool). CLIP's final `proj` to the joint embedding space is not part of it.
Matmuls (patch embedding, attention, MLP) run in the compute dtype (attention.Compute); the
residual stream and the LayerNorms stay float32; each block can be rematerialized (models/remat.py).

Names: B frames, G patches per side, N tokens (1 + G^2), D width, M MLP width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Float32, UInt8

from controlvla_jax.models import remat
from controlvla_jax.models.attention import FLOAT32, Compute, MultiHeadAttention, default_init
from controlvla_jax.models.config import VisionConfig

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
LN_EPS = 1e-5  # CLIP's LayerNorm epsilon (PyTorch's default)

normal = default_init  # CLIP's normal(0.02), defined once in attention.py
zeros = nnx.initializers.zeros


def quick_gelu(x: jax.Array) -> jax.Array:
  """CLIP's GELU approximation, x * sigmoid(1.702 x)."""
  return x * jax.nn.sigmoid(1.702 * x)


class MLP(nnx.Module):
  """D -> M -> D with CLIP's quick_gelu (or the exact GELU)."""

  def __init__(self, width: int, hidden: int, quick: bool, *, rngs: nnx.Rngs, dtype=jnp.float32):
    self.quick = quick
    self.fc1 = nnx.Linear(
      width, hidden, kernel_init=normal, bias_init=zeros, dtype=dtype, rngs=rngs
    )
    self.fc2 = nnx.Linear(
      hidden, width, kernel_init=normal, bias_init=zeros, dtype=dtype, rngs=rngs
    )

  def __call__(self, x: jax.Array) -> jax.Array:
    h = self.fc1(x)
    h = quick_gelu(h) if self.quick else jax.nn.gelu(h, approximate=False)
    return self.fc2(h)


class ResidualBlock(nnx.Module):
  """CLIP's pre-LN block: x + attn(ln_1(x)), then x + mlp(ln_2(x)). [B, N, D] -> [B, N, D].

  Shared with CLIP's text tower (controlvla_jax/text/clip_text.py), which passes a causal mask.
  """

  def __init__(
    self,
    width: int,
    num_heads: int,
    mlp_width: int,
    quick: bool,
    *,
    rngs: nnx.Rngs,
    compute: Compute = FLOAT32,
  ):
    self.ln_1 = nnx.LayerNorm(width, epsilon=LN_EPS, rngs=rngs)
    self.attn = MultiHeadAttention(width, num_heads, rngs=rngs, compute=compute)
    self.ln_2 = nnx.LayerNorm(width, epsilon=LN_EPS, rngs=rngs)
    self.mlp = MLP(width, mlp_width, quick, rngs=rngs, dtype=compute.jnp_dtype)

  def __call__(self, x_BxNxD: jax.Array, mask_NxN: jax.Array | None = None) -> jax.Array:
    x_BxNxD = x_BxNxD + self.attn(self.ln_1(x_BxNxD), mask_TxS=mask_NxN)
    return x_BxNxD + self.mlp(self.ln_2(x_BxNxD))


class VisionEncoder(nnx.Module):
  """uint8 images [..., H, W, 3] -> float32 tokens [..., N, D] (class token first)."""

  def __init__(
    self,
    cfg: VisionConfig,
    *,
    rngs: nnx.Rngs,
    compute: Compute = FLOAT32,
    remat_policy: str = "none",
  ):
    if cfg.image_size % cfg.patch_size:
      raise ValueError(
        f"image_size {cfg.image_size} is not a multiple of patch_size {cfg.patch_size}"
      )
    p, d = cfg.patch_size, cfg.width
    self.cfg, self.remat_policy = cfg, remat_policy
    self.patch_embed = nnx.Conv(
      3,
      d,
      kernel_size=(p, p),
      strides=(p, p),
      padding="VALID",
      use_bias=False,
      kernel_init=normal,
      dtype=compute.jnp_dtype,
      rngs=rngs,
    )  # kernel [P, P, 3, D]
    self.class_embedding = nnx.Param(normal(rngs.params(), (d,), jnp.float32))
    self.pos_embedding = nnx.Param(normal(rngs.params(), (cfg.num_tokens, d), jnp.float32))
    self.ln_pre = nnx.LayerNorm(d, epsilon=LN_EPS, rngs=rngs)
    self.blocks = nnx.List(
      [
        ResidualBlock(
          d, cfg.num_heads, cfg.mlp_ratio * d, cfg.quick_gelu, rngs=rngs, compute=compute
        )
        for _ in range(cfg.depth)
      ]
    )
    self.ln_post = nnx.LayerNorm(d, epsilon=LN_EPS, rngs=rngs)

  def normalize(self, image_BxHxWx3: jax.Array) -> jax.Array:
    """[0, 255] pixels -> float32 in [0, 1] (`pixel_norm="unit"`, as released) or CLIP-normalized
    (`"clip"`: mean/std per channel)."""
    x = image_BxHxWx3.astype(jnp.float32) / 255.0
    if self.cfg.pixel_norm == "unit":
      return x
    if self.cfg.pixel_norm != "clip":
      raise ValueError(f"vision.pixel_norm={self.cfg.pixel_norm!r}; use unit or clip")
    mean = np.asarray(CLIP_MEAN, np.float32).reshape(1, 1, 1, 3)
    std = np.asarray(CLIP_STD, np.float32).reshape(1, 1, 1, 3)
    return (x - mean) / std

  def __call__(self, image: UInt8[jax.Array, "*lead H W 3"]) -> Float32[jax.Array, "*lead N D"]:
    """Encodes frames of any leading shape; H = W = cfg.image_size. -> float32 [..., N, D]."""
    s = self.cfg.image_size
    if image.shape[-3:] != (s, s, 3):
      raise ValueError(f"expected images [..., {s}, {s}, 3], got {image.shape}")
    lead = image.shape[:-3]
    x = self.normalize(image.reshape((-1, s, s, 3)))
    patches_BxGxGxD = self.patch_embed(x)
    b, d = patches_BxGxGxD.shape[0], self.cfg.width
    patches_BxGGxD = patches_BxGxGxD.reshape(b, -1, d)
    cls_Bx1xD = jnp.broadcast_to(self.class_embedding[...].reshape(1, 1, d), (b, 1, d))
    patches_BxGGxD = patches_BxGGxD.astype(jnp.float32)  # the residual stream stays float32
    x_BxNxD = jnp.concatenate([cls_Bx1xD, patches_BxGGxD], axis=1) + self.pos_embedding[...][None]
    x_BxNxD = self.ln_pre(x_BxNxD)
    for block in self.blocks:
      x_BxNxD = remat.call(block, self.remat_policy, x_BxNxD)
    x_BxNxD = self.ln_post(x_BxNxD)
    return x_BxNxD.reshape(lead + x_BxNxD.shape[1:])


def build(
  cfg: VisionConfig, *, rngs: nnx.Rngs, compute: Compute = FLOAT32, remat_policy: str = "none"
) -> nnx.Module:
  """The image encoder `cfg.kind` names: the CLIP ViT, or the small conv encoder."""
  if cfg.kind == "vit":
    return VisionEncoder(cfg, rngs=rngs, compute=compute, remat_policy=remat_policy)
  if cfg.kind == "conv":
    from controlvla_jax.models.conv_vision import ConvEncoder

    return ConvEncoder(cfg, rngs=rngs, dtype=compute.jnp_dtype)
  raise ValueError(f"vision.kind={cfg.kind!r}; use vit or conv")
