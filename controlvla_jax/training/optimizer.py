"""AdamW with per-group learning rates, warm-up + cosine decay (or a constant lr), global-norm
clipping, and EMA.

The optimizer is built over the trainable parameters only, so frozen parameters have no
optimizer state at all (the point of the gradient-masked fine-tuning modes on one accelerator).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from controlvla_jax.config import OptimizerConfig
from controlvla_jax.nnx_utils import path_str

# The vision lr group: the ViT and, as in the released optimizer, the object encoder (its
# `control_obs_encoder` parameters train at obs_encoder_lr). Everything else is "default".
GROUPS = {"vision": lambda path: path.startswith(("vision/", "object_encoder/"))}


class Optimizer(NamedTuple):
  tx: optax.GradientTransformation
  schedules: dict[str, optax.Schedule]  # group -> lr by step; the trainer logs "default"'s


def schedule(peak: float, cfg: OptimizerConfig, total_steps: int) -> optax.Schedule:
  warmup = min(cfg.warmup_steps, max(total_steps - 1, 0))
  if cfg.schedule == "constant":
    ramp = optax.linear_schedule(0.0, peak, max(warmup, 1))
    return optax.join_schedules([ramp, optax.constant_schedule(peak)], [warmup])
  return optax.warmup_cosine_decay_schedule(0.0, peak, warmup, max(total_steps, warmup + 1), 0.0)


def labels(trainable: nnx.State) -> nnx.State:
  """Group name of every trainable leaf, as a state of the same structure (a prefix for optax)."""

  def label(path, _):
    p = path_str(path)
    return next((g for g, match in GROUPS.items() if match(p)), "default")

  return nnx.map_state(label, trainable)


def make(cfg: OptimizerConfig, total_steps: int, trainable: nnx.State) -> Optimizer:
  """The transformation over `trainable` and the schedules it was built with (built once: the
  train step reads the logged learning rate from the same functions)."""
  schedules = {
    "default": schedule(cfg.lr, cfg, total_steps),
    "vision": schedule(cfg.vision_lr, cfg, total_steps),
  }
  adamw = lambda lr: optax.adamw(
    lr, b1=cfg.betas[0], b2=cfg.betas[1], weight_decay=cfg.weight_decay
  )
  groups = optax.multi_transform({g: adamw(lr) for g, lr in schedules.items()}, labels(trainable))
  clip = clip_by_global_norm(cfg.grad_clip) if cfg.grad_clip > 0 else optax.identity()
  return Optimizer(optax.chain(clip, groups), schedules)


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
  """optax.clip_by_global_norm as one scalar factor: g * min(1, max_norm / |g|).

  optax's `where(|g| < max_norm, g, g / |g| * max_norm)` is a select and a divide per element,
  which XLA:CPU writes out as a clipped copy of every gradient (read twice more by AdamW's mu and
  nu updates); a scalar multiply fuses into them instead: 3 fewer passes over the gradients.
  """

  def update(updates, state, params=None):
    del params
    g_norm = optax.global_norm(updates)
    scale = jnp.where(g_norm < max_norm, 1.0, max_norm / g_norm).astype(jnp.float32)
    return jax.tree.map(lambda g: g * scale.astype(g.dtype), updates), state

  return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def ema_decay(step: jax.Array, cfg: OptimizerConfig) -> jax.Array:
  """Diffusion Policy's EMA: 1 - (1 + step)^-power, capped at max_decay (0 at step 0)."""
  decay = 1.0 - (1.0 + step.astype(jnp.float32)) ** -cfg.ema_power
  return jnp.clip(decay, 0.0, cfg.ema_max_decay)


def ema_update(ema, params, decay):
  return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)
