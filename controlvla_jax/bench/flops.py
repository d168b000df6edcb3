"""FLOPs counted from the model's shapes (2 m n k per matmul), and XLA's own count to check them.

Only matmuls (dense layers, attention scores and their weighted sums, the patch convolution) are
counted: elementwise work, norms and the optimizer are left out, as is usual for MFU. A training
step costs 3 forward passes (the backward pass is two matmuls per forward one).

Names: B batch, A action tokens, M memory tokens without time, C control tokens without time,
D width, F FFN width, E action dim, L layers.
"""

from __future__ import annotations

import math
import re
from typing import Any

from controlvla_jax.models.config import PolicyConfig, VisionConfig

TRAIN_FACTOR = 3  # forward + backward (input and weight gradients)


def dense(rows: int, d_in: int, d_out: int) -> int:
  """A [rows, d_in] x [d_in, d_out] matmul."""
  return 2 * rows * d_in * d_out


def attention_core(batch: int, queries: int, keys: int, width: int) -> int:
  """Q K^T and weights x V over all heads (heads split the width, so they do not appear)."""
  return 2 * 2 * batch * queries * keys * width


def denoiser_step(
  cfg: PolicyConfig, batch: int, memory: int, control: int = 0, time_kv: bool = True
) -> int:
  """One denoiser call on x_t with the memory keys/values already cached (a denoising step);
  `time_kv=False`: the time token's keys/values are given too (the sampler computes them once)."""
  d, a, e = cfg.denoiser.width, cfg.action_horizon, cfg.action_dim
  f, rows = cfg.denoiser.mlp_ratio * d, batch * a
  per_layer = (
    4 * dense(rows, d, d)
    + attention_core(batch, a, a, d)  # self-attention
    + 2 * dense(rows, d, d)
    + attention_core(batch, a, memory + 1, d)  # cross Q, O
    + dense(rows, d, f)
    + dense(rows, f, d)
  )  # FFN
  if control:  # the control stream shares Q and the output projection
    per_layer += attention_core(batch, a, control + 1, d)
  if time_kv:
    per_layer += (2 + 2 * bool(control)) * dense(batch, d, d)  # time token K, V (K_z, V_z)
  return cfg.denoiser.depth * per_layer + dense(rows, e, d) + dense(rows, d, e)


def memory_kv(cfg: PolicyConfig, batch: int, memory: int, control: int = 0) -> int:
  """Keys/values of the step-independent memory (and control) tokens, all layers."""
  d = cfg.denoiser.width
  return cfg.denoiser.depth * 2 * (dense(batch * memory, d, d) + dense(batch * control, d, d))


def vision_forward(cfg: VisionConfig, frames: int) -> int:
  """The ViT on `frames` images: patch embedding and every block (ln_post is elementwise)."""
  n, d, p = cfg.num_tokens, cfg.width, cfg.patch_size
  patches = (cfg.image_size // p) ** 2
  block = (
    4 * dense(frames * n, d, d)
    + attention_core(frames, n, n, d)
    + 2 * dense(frames * n, d, cfg.mlp_ratio * d)
  )
  return dense(frames * patches, p * p * 3, d) + cfg.depth * block


def encoders_forward(cfg: PolicyConfig, batch: int) -> int:
  """Observation encoders of the policy: ViT, vision projection, proprio MLP, text projection."""
  t, d = cfg.obs_horizon, cfg.denoiser.width
  vision_tokens = batch * t * cfg.vision.num_tokens
  proprio = (
    sum(dense(batch * t, n, d) for n in cfg.proprio_keys)
    if cfg.proprio_keys
    else dense(batch * t, cfg.proprio_dim, d) + dense(batch * t, d, d)
  )
  return (
    vision_forward(cfg.vision, batch * t)
    + dense(vision_tokens, cfg.vision.width, d)
    + proprio
    + dense(batch, cfg.text_dim, d)
  )


def denoiser_train(cfg: PolicyConfig, batch: int, memory: int, control: int = 0) -> int:
  """A training step of the denoiser alone, on given memory tokens."""
  return TRAIN_FACTOR * (
    memory_kv(cfg, batch, memory, control) + denoiser_step(cfg, batch, memory, control)
  )


def policy_train(cfg: PolicyConfig, batch: int) -> int:
  """A training step of the whole policy (object branch excluded: its CNN is negligible)."""
  m = cfg.memory_length - 1
  return TRAIN_FACTOR * encoders_forward(cfg, batch) + denoiser_train(cfg, batch, m)


def policy_train_mode(cfg: PolicyConfig, batch: int, mode: str = "full") -> int:
  """A fine-tuning step's matmul FLOPs in `mode` (training/trainable.py): full is policy_train;
  with the ViT frozen (branch_denoiser, branch) it runs forward only (nothing needs its
  gradient); in branch mode the frozen denoiser still runs backward for its input gradients
  (the branch's K_z/V_z sit inside it) but skips its weight gradients, about 2/3 of its 3x."""
  if mode == "full":
    return policy_train(cfg, batch)
  m = cfg.memory_length - 1
  vision = vision_forward(cfg.vision, batch * cfg.obs_horizon)
  rest = encoders_forward(cfg, batch) - vision
  denoiser = denoiser_train(cfg, batch, m)
  if mode == "branch":  # the token projections are frozen too: forward only
    return vision + rest + denoiser * 2 // 3
  return vision + TRAIN_FACTOR * rest + denoiser


def ddim_chunk(cfg: PolicyConfig, batch: int, memory: int, *, encoders: bool = False) -> int:
  """One sampled chunk: memory keys/values and the time token's for every step once, then
  `inference_steps` denoiser calls."""
  steps, d = cfg.diffusion.inference_steps, cfg.denoiser.width
  once = memory_kv(cfg, batch, memory) + cfg.denoiser.depth * 2 * dense(steps, d, d)
  total = once + steps * denoiser_step(cfg, batch, memory, time_kv=False)
  return total + (encoders_forward(cfg, batch) if encoders else 0)


def xla_cost(compiled: Any) -> dict[str, float]:
  """XLA's cost analysis of a compiled executable: {'flops', 'bytes accessed', ...}."""
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):  # older jaxlibs return one dict per computation
    cost = cost[0]
  return {
    k: float(v)
    for k, v in (cost or {}).items()
    if k in ("flops", "bytes accessed", "transcendentals")
  }


_DOT = re.compile(
  r"stablehlo\.dot_general.*?contracting_dims = \[([\d, ]*)\] x .*?"
  r": \(tensor<([\dx]+)x\w+>, tensor<[\dx]+x\w+>\) -> tensor<([\dx]+)x\w+>"
)


def stablehlo_dot_flops(text: str) -> int:
  """2 x result size x contracted size, summed over every dot_general of a lowered module.

  Args:
    text: `jax.jit(f).lower(...).as_text()` (StableHLO, before XLA's optimizations; functions
      are inlined by JAX, so each dot appears as often as it runs).
  """
  total = 0
  for contracting, lhs, result in _DOT.findall(text):
    lhs_dims = [int(d) for d in lhs.split("x")]
    k = math.prod(lhs_dims[int(i)] for i in contracting.replace(" ", "").split(",") if i)
    total += 2 * math.prod(int(d) for d in result.split("x")) * k
  return total


def conv3x3(out_side: int, c_in: int, c_out: int) -> int:
  """A 3x3 convolution with `out_side` x `out_side` outputs."""
  return dense(out_side * out_side, 9 * c_in, c_out)


def conv_encoder_forward(cfg: VisionConfig, frames: int) -> tuple[int, int]:
  """The conv encoder (models/conv_vision.py) on `frames` images.
  -> (FLOPs of the patchify, which needs no input gradient; FLOPs of the rest)."""
  s, p, channels = cfg.image_size, cfg.patch_size, cfg.conv_channels
  side = s // p
  patchify = dense(frames * side * side, p * p * 3, channels[0])
  rest = 0
  for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
    side //= 2
    rest += frames * (conv3x3(side, c_in, c_out) + conv3x3(side, c_out, c_out))
  rest += dense(frames * side * side, channels[-1], cfg.width)
  if cfg.keypoints:
    level_side = s // p // 2 ** (cfg.keypoint_level % len(channels))
    level_c = channels[cfg.keypoint_level % len(channels)]
    rest += dense(frames * level_side**2, level_c, cfg.keypoints)
    rest += dense(frames, 2 * cfg.keypoints, cfg.width)
  return patchify, rest


def object_encoder_forward(cfg: PolicyConfig, batch: int) -> tuple[int, int, int]:
  """The object encoder on one frame of masks. -> (FLOPs without any gradient: the crops'
  resize and the mask geometry; the first conv, which needs no input gradient; the rest)."""
  o, d = cfg.objects, cfg.denoiser.width
  masks, c, s = batch * o.num_objects, o.crop_size, cfg.vision.image_size
  c1, c2 = o.cnn_channels
  fixed = masks * (2 * c * s * (s + c) + 2 * 2 * s * s)  # crop_resize's einsum, two centroid sums
  first = masks * conv3x3(c, 1, c1)
  rest = masks * conv3x3(c // 2, c1, c2) + dense(masks, c2, d)
  return fixed, first, rest


def sim_policy_train(cfg: PolicyConfig, batch: int) -> int:
  """A training step of the simulation policy (conv encoder, object branch), every parameter
  training: 3x the forward pass, but 2x for the layers that take the inputs (no input gradient)
  and 1x for what no gradient reaches (the masks' crops)."""
  t, d = cfg.obs_horizon, cfg.denoiser.width
  patchify, conv = conv_encoder_forward(cfg.vision, batch * t)
  vision_tokens = batch * t * cfg.vision.num_tokens
  proprio = (
    sum(dense(batch * t, n, d) for n in cfg.proprio_keys)
    if cfg.proprio_keys
    else dense(batch * t, cfg.proprio_dim, d) + dense(batch * t, d, d)
  )
  inputs = patchify + dense(batch, cfg.text_dim, d)
  rest = conv + dense(vision_tokens, cfg.vision.width, d) + proprio
  control = 0
  if cfg.object_branch:
    fixed, first, obj_rest = object_encoder_forward(cfg, batch)
    inputs += first
    rest += obj_rest
    control = cfg.control_length - 1
  m = cfg.memory_length - 1
  return (
    (fixed if cfg.object_branch else 0)
    + 2 * inputs
    + TRAIN_FACTOR * rest
    + denoiser_train(cfg, batch, m, control)
  )


def sim_chunk(cfg: PolicyConfig, steps: int) -> int:
  """One batch-1 chunk of the simulation policy: its encoders, the memory (and control) K/V
  and the time token's for every step once, then `steps` denoiser calls."""
  d = cfg.denoiser.width
  patchify, conv = conv_encoder_forward(cfg.vision, cfg.obs_horizon)
  enc = patchify + conv + dense(cfg.obs_horizon * cfg.vision.num_tokens, cfg.vision.width, d)
  control = 0
  if cfg.object_branch:
    enc += sum(object_encoder_forward(cfg, 1))
    control = cfg.control_length - 1
  m = cfg.memory_length - 1
  once = memory_kv(cfg, 1, m, control)
  once += cfg.denoiser.depth * (2 + 2 * bool(control)) * dense(steps, d, d)
  return enc + once + steps * denoiser_step(cfg, 1, m, control, time_kv=False)
