"""CLIP ViT weights from a local file (OpenAI/open_clip, Hugging Face or timm names) into ours.

Every layout is a list of `Rule`s (source name, source shape, our paths, conversion); the file is
checked against them and the result against the abstract VisionEncoder state, so a load is all or
nothing. PyTorch layouts: Linear weights are [out, in] (ours [in, out]); conv weights
[D, 3, P, P] (ours [P, P, 3, D]); fused attention in-projections [3D, D] are q, k, v stacked, each
with outputs ordered (head, head dim), which our HeadProjection kernels [D, H, K] keep.
`controlvla convert-weights` writes the result once in our .npz format, which training reads.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.cache import cache_root
from controlvla_jax.models.config import VisionConfig
from controlvla_jax.models.vision import VisionEncoder
from controlvla_jax.weights.tensors import (
  META_KEY,
  Rule,
  WeightsMismatchError,
  apply_to,
  assemble,
  convert,
  read_npz,
  read_tensors,
  save_npz,
)

__all__ = [
  "LAYOUTS",
  "VISION_FILE",
  "WeightsMismatchError",
  "apply_to",
  "block_rules",
  "convert_tensors",
  "convert_vision_file",
  "default_weights_dir",
  "detect_layout",
  "load_vision_weights",
  "vision_rules",
]

LAYOUTS = ("openai", "hf", "timm")
VISION_FILE = "vision.npz"  # what convert-weights writes into its --out folder
# Per-block names: q/k/v fused into one [3D, D] tensor ("qkv") or separate (HF).
BLOCK_NAMES = {
  "openai": dict(
    ln_1="ln_1.",
    ln_2="ln_2.",
    qkv="attn.in_proj_",
    out="attn.out_proj.",
    fc1="mlp.c_fc.",
    fc2="mlp.c_proj.",
  ),
  "timm": dict(
    ln_1="norm1.", ln_2="norm2.", qkv="attn.qkv.", out="attn.proj.", fc1="mlp.fc1.", fc2="mlp.fc2."
  ),
  "hf": dict(
    ln_1="layer_norm1.",
    ln_2="layer_norm2.",
    q="self_attn.q_proj.",
    k="self_attn.k_proj.",
    v="self_attn.v_proj.",
    out="self_attn.out_proj.",
    fc1="mlp.fc1.",
    fc2="mlp.fc2.",
  ),
}


def default_weights_dir() -> pathlib.Path:
  """Where converted weights go by default: ~/.cache/controlvla_jax/weights (XDG_CACHE_HOME)."""
  return cache_root() / "weights"


def _ln(src: str, dst: str, d: int) -> list[Rule]:
  return [Rule(src + "weight", (d,), (dst + "scale",)), Rule(src + "bias", (d,), (dst + "bias",))]


def _linear(src: str, dst: str, d_in: int, d_out: int) -> list[Rule]:
  return [
    Rule(src + "weight", (d_out, d_in), (dst + "kernel",), lambda w: (w.T,)),
    Rule(src + "bias", (d_out,), (dst + "bias",)),
  ]


def _heads_in(src: str, dst: str, d: int, h: int) -> list[Rule]:
  """A [D, D] q/k/v projection -> kernel [D, H, K], bias [H, K]."""
  return [
    Rule(src + "weight", (d, d), (dst + "kernel",), lambda w: (w.T.reshape(d, h, d // h),)),
    Rule(src + "bias", (d,), (dst + "bias",), lambda b: (b.reshape(h, d // h),)),
  ]


def _fused_qkv(src: str, dst: str, d: int, h: int) -> list[Rule]:
  """[3D, D] weight / [3D] bias of q, k, v stacked -> three kernels [D, H, K], biases [H, K]."""
  names = tuple(dst + n for n in ("query/", "key/", "value/"))
  split_w = lambda w: tuple(x.T.reshape(d, h, d // h) for x in np.split(w, 3))
  split_b = lambda b: tuple(x.reshape(h, d // h) for x in np.split(b, 3))
  return [
    Rule(src + "weight", (3 * d, d), tuple(n + "kernel" for n in names), split_w),
    Rule(src + "bias", (3 * d,), tuple(n + "bias" for n in names), split_b),
  ]


def block_rules(layout: str, src: str, dst: str, d: int, h: int, m: int) -> list[Rule]:
  """One CLIP residual block (width d, h heads, MLP width m) of `layout` -> vision.ResidualBlock."""
  n = BLOCK_NAMES[layout]
  rules = _ln(src + n["ln_1"], dst + "ln_1/", d) + _ln(src + n["ln_2"], dst + "ln_2/", d)
  if "qkv" in n:
    rules += _fused_qkv(src + n["qkv"], dst + "attn/", d, h)
  else:
    for part, name in (("q", "query/"), ("k", "key/"), ("v", "value/")):
      rules += _heads_in(src + n[part], dst + "attn/" + name, d, h)
  rules.append(
    Rule(
      src + n["out"] + "weight",
      (d, d),
      (dst + "attn/out/kernel",),
      lambda w: (w.T.reshape(h, d // h, d),),
    )
  )
  rules.append(Rule(src + n["out"] + "bias", (d,), (dst + "attn/out/bias",)))
  rules += _linear(src + n["fc1"], dst + "mlp/fc1/", d, m)
  return rules + _linear(src + n["fc2"], dst + "mlp/fc2/", m, d)


def vision_rules(layout: str, cfg: VisionConfig, hf_prefix: str = "vision_model."):
  """-> (rules, in_scope, ignored): the ViT's tensors in `layout`, and the names left unused.

  Hugging Face files name the tower "vision_model." (CLIPModel, and CLIPVisionModel before
  transformers 5) or nothing (CLIPVisionModel from transformers 5): `hf_prefix` says which.
  """
  d, p, t, h, m = (
    cfg.width,
    cfg.patch_size,
    cfg.num_tokens,
    cfg.num_heads,
    cfg.mlp_ratio * cfg.width,
  )
  conv = lambda w: (w.transpose(2, 3, 1, 0),)  # [D, 3, P, P] -> [P, P, 3, D]
  if layout == "openai":
    pre, names = (
      "visual.",
      (
        "conv1.weight",
        "class_embedding",
        "positional_embedding",
        "ln_pre.",
        "transformer.resblocks.{}.",
        "ln_post.",
      ),
    )
    ignored = {"visual.proj"}  # the projection to CLIP's joint space; we keep all tokens instead
  elif layout == "hf":
    pre, names = (
      hf_prefix,
      (
        "embeddings.patch_embedding.weight",
        "embeddings.class_embedding",
        "embeddings.position_embedding.weight",
        "pre_layrnorm.",
        "encoder.layers.{}.",
        "post_layernorm.",
      ),
    )
    ignored = {pre + "embeddings.position_ids"}  # a buffer of older checkpoints
  elif layout == "timm":
    pre, names = (
      "",
      ("patch_embed.proj.weight", "cls_token", "pos_embed", "norm_pre.", "blocks.{}.", "norm."),
    )
    ignored = {"head.weight", "head.bias"}  # timm's classifier / projection head
  else:
    raise ValueError(f"unknown layout {layout!r}: expected one of {LAYOUTS} or 'auto'")
  lead = (1, 1) if layout == "timm" else ()  # timm keeps a leading [1, 1] / [1] on embeddings
  rules = [
    Rule(pre + names[0], (d, 3, p, p), ("patch_embed/kernel",), conv),
    Rule(pre + names[1], lead + (d,), ("class_embedding",), lambda a: (a.reshape(d),)),
    Rule(pre + names[2], lead[:1] + (t, d), ("pos_embedding",), lambda a: (a.reshape(t, d),)),
  ]
  rules += _ln(pre + names[3], "ln_pre/", d)
  for i in range(cfg.depth):
    rules += block_rules(layout, pre + names[4].format(i), f"blocks/{i}/", d, h, m)
  rules += _ln(pre + names[5], "ln_post/", d)
  return rules, (lambda k: k.startswith(pre)), ignored.__contains__


def detect_layout(tensors: dict) -> str:
  for layout, probe in (
    ("openai", "visual.conv1.weight"),
    ("timm", "patch_embed.proj.weight"),
    ("hf", "vision_model.embeddings.patch_embedding.weight"),
    ("hf", "embeddings.patch_embedding.weight"),
  ):
    if probe in tensors:
      return layout
  raise ValueError(
    f"cannot tell the layout of these tensors (first names: {sorted(tensors)[:5]}); "
    f"pass one of {LAYOUTS}"
  )


def _abstract(cfg: VisionConfig) -> nnx.State:
  return nnx.state(nnx_utils.abstract(lambda key: VisionEncoder(cfg, rngs=nnx.Rngs(key))))


def _architecture(cfg: VisionConfig) -> dict:
  """What decides the ViT's tensors (not where they come from, how pixels are scaled, nor the
  conv encoder's fields, which a ViT does not have)."""
  skip = ("weights", "pixel_norm", "kind", "conv_channels")
  return {k: v for k, v in dataclasses.asdict(cfg).items() if k not in skip}


def _resolve(path) -> pathlib.Path:
  path = pathlib.Path(os.path.expandvars(os.path.expanduser(str(path))))
  return path / VISION_FILE if path.is_dir() else path


def load_vision_weights(path, cfg: VisionConfig, layout: str = "auto") -> nnx.State:
  """The weights at `path` as a State matching nnx.state(VisionEncoder(cfg)) exactly.

  `path`: our converted .npz (or the folder convert-weights wrote), or a checkpoint in one of
  LAYOUTS (.safetensors, .npz; PyTorch files where torch is installed).
  """
  path = _resolve(path)
  ours = read_npz(path)
  if ours is not None:
    arrays, meta = ours
    if meta.get("config") != _architecture(cfg):
      raise ValueError(
        f"{path} was converted for {meta.get('config')}, not for {_architecture(cfg)}"
      )
    return assemble(_abstract(cfg), arrays, str(path))
  flat, _ = convert_tensors(read_tensors(path), cfg, layout, str(path))
  return assemble(_abstract(cfg), flat, str(path))


def convert_tensors(tensors: dict, cfg: VisionConfig, layout: str, source: str):
  """-> ({our path: array}, {"layout": ..., "unused": [names]}) for a file's tensors."""
  layout = detect_layout(tensors) if layout == "auto" else layout
  hf_prefix = "vision_model." if any(k.startswith("vision_model.") for k in tensors) else ""
  rules, in_scope, ignored = vision_rules(layout, cfg, hf_prefix)
  flat = convert(tensors, rules, f"{source} ({layout} layout)", in_scope, ignored)
  used = {r.source for r in rules}
  return flat, {
    "layout": layout,
    "unused": sorted(k for k in tensors if k not in used and k != META_KEY),
  }


def convert_vision_file(
  src, out_dir, cfg: VisionConfig, layout: str = "auto"
) -> tuple[pathlib.Path, dict]:
  """Converts a checkpoint once into `out_dir`/vision.npz. -> (written path, report)."""
  src = pathlib.Path(src)
  flat, report = convert_tensors(read_tensors(src), cfg, layout, str(src))
  state = assemble(_abstract(cfg), flat, str(src))
  out = pathlib.Path(os.path.expanduser(str(out_dir))) / VISION_FILE
  save_npz(
    out,
    state,
    {
      "module": "VisionEncoder",
      "config": _architecture(cfg),
      "source": src.name,
      "layout": report["layout"],
    },
  )
  return out, report
