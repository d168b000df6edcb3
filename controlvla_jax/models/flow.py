"""Flow matching with Euler sampling (pi0's action head, Black et al. 2024), and real-time
chunking's guided inpainting for it (Black et al. 2025, "Real-Time Execution of Action Chunking
Flow Policies").

Conventions (pi0's): t = 1 is noise, t = 0 the actions; x_t = t * noise + (1 - t) * actions,
and the denoiser predicts the velocity v = dx_t/dt = noise - actions, so the clean chunk it
implies at x_t is x_t - t * v. A chunk is `euler_steps` Euler steps x += dt * v from t = 1 to 0.
Prefix conditioning shares `Prefix`, `inpaint` and `pull_toward` with DDIM (models/diffusion.py).

Only arrays live here; the sampler takes the denoiser as a function so it can be scanned.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax import keys
from controlvla_jax.models.config import FlowConfig
from controlvla_jax.models.diffusion import GUIDANCE_MAX, Prefix, inpaint, pull_toward


def sample_times(cfg: FlowConfig, r_t: jax.Array) -> jax.Array:
  """float32 [B] training times time_min + (1 - time_min) * Beta(a, b), one per key of r_t [B]."""
  beta = jax.vmap(lambda k: jax.random.beta(k, cfg.time_beta_a, cfg.time_beta_b))(r_t)
  return cfg.time_min + (1.0 - cfg.time_min) * beta.astype(jnp.float32)


def interpolate(x0_BxAxE, noise_BxAxE, t_B):
  """x_t = t * noise + (1 - t) * x0: the straight path from the actions (t = 0) to noise (1)."""
  t = t_B[:, None, None]
  return t * noise_BxAxE + (1.0 - t) * x0_BxAxE


def training_example(cfg: FlowConfig, x0_BxAxE, r_noise, r_perturb, r_t):
  """A flow-matching training input from clean actions, with per-sample keys [B].

  `r_perturb` is unused: DDPM's input perturbation has no counterpart in pi0's recipe (the
  argument keeps one signature for both heads and the diffusion head's key draws as they were).

  Returns:
    (x_t [B, A, E], t [B] float32 in (time_min, 1], the target velocity noise - x0 [B, A, E]).
  """
  del r_perturb
  noise = keys.normal(r_noise, x0_BxAxE.shape)
  t = sample_times(cfg, r_t)
  return interpolate(x0_BxAxE, noise, t), t, noise - x0_BxAxE


def euler_times(cfg: FlowConfig) -> np.ndarray:
  """float32 [euler_steps + 1]: 1, 1 - 1/n, ..., 0; step i goes from entry i to entry i + 1
  (the last is exactly 0, so a hard prefix lands exactly)."""
  n = cfg.euler_steps
  return (1.0 - np.arange(n + 1) / n).astype(np.float32)


def guidance_weight(t, guidance_max: float = GUIDANCE_MAX):
  """RTC's min(beta, (1 - tau) / (tau r_tau^2)), r_tau^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2),
  at tau = 1 - t (the paper's time runs from noise at 0): (t^2 + (1 - t)^2) / (t (1 - t)), which
  is infinite at both ends, where the cap holds."""
  t = jnp.asarray(t, jnp.float32)
  w = (jnp.square(t) + jnp.square(1.0 - t)) / jnp.maximum(t * (1.0 - t), 1e-12)
  return jnp.minimum(jnp.float32(guidance_max), w)


def euler_sample(
  v_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
  noise,
  cfg: FlowConfig,
  prefix: Prefix | None = None,
  hard: bool = False,
  guidance_max: float = GUIDANCE_MAX,
  clean: bool = False,
):
  """`euler_steps` Euler steps of the velocity field from `noise` [B, T_a, D_a] (t = 1) to t = 0.

  Args:
    v_fn: (x_t [B, T_a, D_a], t [] float32, i [] int32) -> predicted velocity of the same shape;
      i is the step's index (the scan carries it, as DDIM's does).
    noise: the initial sample x_1.
    prefix: None samples freely (exactly the unconditioned code path). With `hard`, inpainting:
      before every step and after the last, the prefix positions of x_t are replaced by
      t * noise + (1 - t) * prefix (the path the prefix would take with the initial noise), so
      at t = 0 they hold the prefix exactly. Without it, real-time chunking's guided inpainting:
      the velocity is corrected by the VJP of weights * (prefix - x0_hat) through
      x0_hat(x_t) = x_t - t v(x_t), times `guidance_weight(t)` (capped at `guidance_max`).
      With `clean` (a policy trained for it, models/prefix_training.py): the prefix positions
      hold the clean prefix (the t = 0 end) before every step and after the last, as in
      training (no guidance, `hard` ignored).
  Returns:
    x_0 [B, T_a, D_a] (not clipped: pi0 clips nothing).
  """
  times = euler_times(cfg)
  clean = clean and prefix is not None
  soft, hard = prefix is not None and not (hard or clean), prefix is not None and (hard or clean)

  def predict(x, t, i):
    v = v_fn(x, t, i)
    return x - t * v, v

  def guided(x, t, i):
    _, grad, v = pull_toward(prefix, lambda x: predict(x, t, i), x)
    return v - guidance_weight(t, guidance_max) * grad  # v points to noise: subtract the pull

  def keep(x, t):
    if clean:  # the t = 0 end at every step, as training-time RTC trained it
      return inpaint(prefix, x, jnp.broadcast_to(prefix.actions, x.shape))
    return inpaint(prefix, x, t * noise + (1.0 - t) * prefix.actions)

  def step(x, inputs):
    i, t, t_next = inputs
    v = guided(x, t, i) if soft else v_fn(x, t, i)
    x = x + (t_next - t) * v
    return (keep(x, t_next) if hard else x), None

  x_1 = keep(noise, times[0]) if hard else noise
  index = jnp.arange(cfg.euler_steps, dtype=jnp.int32)
  x0, _ = jax.lax.scan(step, x_1, (index, jnp.asarray(times[:-1]), jnp.asarray(times[1:])))
  return x0
