"""DDPM training and DDIM sampling with epsilon prediction (the schedule math of `diffusers`).

Only arrays live here; the sampler takes the denoiser as a function so it can be scanned.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax.models.config import DiffusionConfig


def betas(cfg: DiffusionConfig) -> np.ndarray:
  """float64 [train_steps] noise schedule."""
  n = cfg.train_steps
  if cfg.beta_schedule == "squaredcos_cap_v2":  # Nichol & Dhariwal's cosine schedule
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    return np.array([min(1 - f((i + 1) / n) / f(i / n), 0.999) for i in range(n)])
  if cfg.beta_schedule == "linear":
    return np.linspace(1e-4, 2e-2, n)
  raise ValueError(f"unknown beta_schedule {cfg.beta_schedule!r}; use squaredcos_cap_v2 or linear")


@dataclasses.dataclass(frozen=True)
class Schedule:
  alphas_cumprod: np.ndarray  # float64 [train_steps]

  @classmethod
  def create(cls, cfg: DiffusionConfig) -> Schedule:
    return cls(np.cumprod(1.0 - betas(cfg)))

  def add_noise(self, x0, noise, t_B):
    """q(x_t | x_0): sqrt(a_t) x0 + sqrt(1 - a_t) noise, per-sample timestep t_B [B]."""
    a = jnp.asarray(self.alphas_cumprod, jnp.float32)[t_B][:, None, None]
    return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * noise


def ddim_timesteps(cfg: DiffusionConfig) -> np.ndarray:
  """int32 [inference_steps], decreasing ("leading" spacing, as diffusers' DDIMScheduler)."""
  ratio = cfg.train_steps // cfg.inference_steps
  return (np.arange(cfg.inference_steps) * ratio)[::-1].astype(np.int32)


def ddim_sample(eps_fn: Callable[[jax.Array, jax.Array], jax.Array], noise, cfg: DiffusionConfig):
  """Deterministic DDIM (eta = 0) from `noise` [B, T_a, D_a] to x_0.

  Args:
    eps_fn: (x_t [B, T_a, D_a], t [] int32) -> predicted noise of the same shape.
    noise: the initial sample x_T.
  Returns:
    x_0 [B, T_a, D_a], clipped to [-clip_sample, clip_sample] when clip_sample > 0.
  """
  acp = np.cumprod(1.0 - betas(cfg))
  ts = ddim_timesteps(cfg)
  ratio = cfg.train_steps // cfg.inference_steps
  a_t = acp[ts].astype(np.float32)
  a_prev = np.where(ts - ratio >= 0, acp[np.maximum(ts - ratio, 0)], 1.0).astype(np.float32)

  def step(x, inputs):
    t, at, ap = inputs
    eps = eps_fn(x, t)
    x0 = (x - jnp.sqrt(1.0 - at) * eps) / jnp.sqrt(at)
    if cfg.clip_sample > 0:
      # As diffusers' default (use_clipped_model_output=False): the direction term keeps eps.
      x0 = jnp.clip(x0, -cfg.clip_sample, cfg.clip_sample)
    return jnp.sqrt(ap) * x0 + jnp.sqrt(1.0 - ap) * eps, None

  x0, _ = jax.lax.scan(step, noise, (jnp.asarray(ts), jnp.asarray(a_t), jnp.asarray(a_prev)))
  return x0
