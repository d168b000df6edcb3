"""A released ControlVLA policy's state dict (DiffusionTransformerTimmKVControlPolicy) onto ours.

`infer_config` reads the model config from the tensor shapes (attention heads are not in them:
they are given); `policy_params` maps every tensor, strictly (models/released.py), with the ViT
through the timm layout of weights/clip_vision.py; `normalizer` returns the released
LinearNormalizer's per-key scale and offset (normalized = x * scale + offset).

What the released policy has and ours holds as a switch: one linear proprio token per low-dim key
and frame, keys in sorted order (`proprio_keys`); pixels / 255 into the ViT (`pixel_norm="unit"`);
the exact GELU in the ViT (timm 0.9.7 builds its CLIP ViTs with nn.GELU: `quick_gelu=False`);
no projection after the ViT when its width is the model's (`vision_proj="identity"`); the shape
CNN's BatchNorm folded into the conv (`objects.norm="none"`).
"""

from __future__ import annotations

import math
import re

import numpy as np

from controlvla_jax.models import config as mc, released
from controlvla_jax.weights import clip_vision
from controlvla_jax.weights.tensors import convert

RGB_KEY = "camera0_rgb_narrow"  # the released observation's camera key


def _count(state, pattern: str) -> int:
  rx = re.compile(pattern)
  return len({m.group(1) for k in state if (m := rx.match(k))})


def low_dim_keys(state) -> list[str]:
  """The proprio keys, in the released encoder's (sorted) token order."""
  keys = {k.split(".")[2] for k in state if k.startswith("obs_encoder.key_projection_map.")}
  return sorted(keys - {RGB_KEY})


def infer_config(state, *, num_heads: int = 4, vision_heads: int | None = None) -> mc.PolicyConfig:
  """Our PolicyConfig of a released policy state dict. `num_heads`: the denoiser's (the
  released run script's 4); `vision_heads`: the ViT's (default: width / 64, as CLIP's)."""
  d, e = state["model.input_emb.weight"].shape
  vit = f"obs_encoder.key_model_map.{RGB_KEY}."
  dv, _, p, _ = state[vit + "patch_embed.proj.weight"].shape
  tokens = state[vit + "pos_embed"].shape[1]
  keys = low_dim_keys(state)
  sizes = tuple(int(state[f"obs_encoder.key_projection_map.{k}.weight"].shape[1]) for k in keys)
  memory = state["model.cond_pos_emb"].shape[1]
  horizon, rest = divmod(memory - 2, tokens + len(sizes))  # T_o x (vision + proprio) + text + time
  if rest:
    raise ValueError(f"cond_pos_emb holds {memory} tokens: not T_o x ({tokens} + {len(sizes)}) + 2")
  n_obj = _count(
    state, r"control_obs_encoder\.key_model_map\.[^.]+\.(\d+)\.global_object_embedding"
  )
  local = f"control_obs_encoder.key_model_map_local.{released.MASK_KEY}.0."
  channels = (
    (state[local + "conv1.weight"].shape[0], state[local + "conv2.weight"].shape[0])
    if n_obj
    else (16, 64)
  )
  vision = mc.VisionConfig(
    image_size=p * math.isqrt(tokens - 1),
    patch_size=p,
    width=dv,
    depth=_count(state, re.escape(vit) + r"blocks\.(\d+)\."),
    num_heads=vision_heads or max(dv // 64, 1),
    mlp_ratio=state[vit + "blocks.0.mlp.fc1.weight"].shape[0] // dv,
    quick_gelu=False,  # the released pin's activation (see models/config.VisionConfig)
    pixel_norm="unit",
  )
  proj = f"obs_encoder.key_projection_map.{RGB_KEY}.weight"
  return mc.PolicyConfig(
    name="released",
    obs_horizon=horizon,
    action_horizon=state["model.pos_emb"].shape[1],
    action_dim=e,
    proprio_dim=sum(sizes),
    proprio_keys=sizes,
    text_dim=state["text_encoder.out_projection.weight"].shape[1],
    vision=vision,
    vision_proj="linear" if proj in state else "identity",
    denoiser=mc.DenoiserConfig(
      width=d,
      depth=_count(state, r"model\.decoder\.layers\.(\d+)\."),
      num_heads=num_heads,
      mlp_ratio=state["model.decoder.layers.0.linear1.weight"].shape[0] // d,
    ),
    objects=mc.ObjectEncoderConfig(num_objects=max(n_obj, 1), cnn_channels=channels, norm="none"),
    object_branch=n_obj > 0,
  )


def _vision(m: released.Mapping, cfg: mc.PolicyConfig) -> None:
  pre = f"obs_encoder.key_model_map.{RGB_KEY}."
  sub = {k[len(pre) :]: v for k, v in m.state.items() if k.startswith(pre)}
  rules, in_scope, ignored = clip_vision.vision_rules("timm", cfg.vision)
  for path, value in convert(
    sub, rules, "the released ViT (timm layout)", in_scope, ignored
  ).items():
    m.put(f"vision/{path}", value)
  m.used.update(pre + k for k in sub)
  d, dv = cfg.denoiser.width, cfg.vision.width
  proj = f"obs_encoder.key_projection_map.{RGB_KEY}"
  if cfg.vision_proj == "linear":
    released.linear(m, proj, "vision_proj", dv, d)
  elif dv != d:  # the released encoder's nn.Identity needs equal widths
    raise ValueError(f"the released ViT is {dv} wide and has no projection to the width {d}")


def policy_params(state, cfg: mc.PolicyConfig) -> tuple[dict[str, np.ndarray], released.Mapping]:
  """-> (our parameters by path, the Mapping with what was ignored and why)."""
  m = released.Mapping(state)
  _vision(m, cfg)
  d = cfg.denoiser.width
  for i, (key, size) in enumerate(zip(low_dim_keys(state), cfg.proprio_keys, strict=True)):
    released.linear(m, f"obs_encoder.key_projection_map.{key}", f"proprio_keys/{i}", size, d)
  released.linear(m, "text_encoder.out_projection", "text_proj", cfg.text_dim, d)
  released.denoiser(m, "model.", "denoiser/", cfg)
  if cfg.object_branch:
    released.object_encoder(m, "control_obs_encoder.", "object_encoder/", cfg.objects, d)
  for name in state:
    if name.startswith("normalizer."):
      m.ignore(name, "the normalizer: see `normalizer`")
    elif name.startswith("text_encoder.model."):
      m.ignore(name, "the frozen CLIP model: instructions are embedded by data.text_encoder")
    elif name.endswith("_dummy_variable"):
      m.ignore(name, "ModuleAttrMixin's empty device marker")
  return m.finish(), m


def normalizer(state) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  """The released LinearNormalizer: key -> (scale, offset), normalized = x * scale + offset."""
  pre = "normalizer.params_dict."
  keys = {k[len(pre) :].split(".")[0] for k in state if k.startswith(pre)}
  return {
    k: (
      np.asarray(state[f"{pre}{k}.scale"], np.float32),
      np.asarray(state[f"{pre}{k}.offset"], np.float32),
    )
    for k in sorted(keys)
  }
