"""DDPM training and DDIM sampling with epsilon prediction (the schedule math of `diffusers`),
and the prefix conditioning both heads share (`Prefix`, `inpaint`, `pull_toward`; the flow
head's sampler is models/flow.py).

Only arrays live here; the sampler takes the denoiser as a function so it can be scanned.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax import keys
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


def training_example(cfg: DiffusionConfig, x0_BxAxE, r_noise, r_perturb, r_t):
  """A DDPM training input from clean actions, with per-sample keys [B] (keys.py).

  Returns:
    (x_t [B, A, E]: x0 noised to the step t, t [B] int32 in [0, train_steps), the target: the
    noise [B, A, E] itself (x_t holds it plus `input_perturbation` times a second draw), x0
    with `prediction="sample"`, or the velocity sqrt(a_t) noise - sqrt(1 - a_t) x0 with
    "v_prediction", which is x0 itself at full noise and still lets x0 = sqrt(a_t) x_t -
    sqrt(1 - a_t) v copy x_t's content near t = 0).
  """
  noise = keys.normal(r_noise, x0_BxAxE.shape)
  perturbed = noise + cfg.input_perturbation * keys.normal(r_perturb, x0_BxAxE.shape)
  t = keys.randint(r_t, x0_BxAxE.shape[0], 0, cfg.train_steps)
  schedule = Schedule.create(cfg)
  prediction = check_prediction(cfg)
  if prediction == "sample":
    target = x0_BxAxE
  elif prediction == "v_prediction":  # diffusers' velocity: sqrt(a_t) noise - sqrt(1 - a_t) x0
    a = jnp.asarray(schedule.alphas_cumprod, jnp.float32)[t][:, None, None]
    target = jnp.sqrt(a) * noise - jnp.sqrt(1.0 - a) * x0_BxAxE
  else:
    target = noise
  return schedule.add_noise(x0_BxAxE, perturbed, t), t, target


PREDICTIONS = ("epsilon", "sample", "v_prediction")


def check_prediction(cfg: DiffusionConfig) -> str:
  if cfg.prediction not in PREDICTIONS:
    raise ValueError(f"diffusion.prediction={cfg.prediction!r}; use one of {PREDICTIONS}")
  return cfg.prediction


def x0_and_eps(prediction: str, out, x_t, a_t):
  """(x_0, eps) implied by the denoiser's output `out` at x_t, for cumulative alpha a_t.

  "epsilon": out is eps; "sample": out is x_0; "v_prediction": out is the velocity
  sqrt(a_t) eps - sqrt(1 - a_t) x_0, so x_0 = sqrt(a_t) x_t - sqrt(1 - a_t) v and
  eps = sqrt(1 - a_t) x_t + sqrt(a_t) v. Returns jax arrays.
  """
  sa, s1a = jnp.sqrt(a_t), jnp.sqrt(1.0 - a_t)
  if prediction == "sample":
    return out, (x_t - sa * out) / s1a
  if prediction == "v_prediction":
    return sa * x_t - s1a * out, s1a * x_t + sa * out
  if prediction == "epsilon":
    return (x_t - s1a * out) / sa, out
  raise ValueError(f"diffusion.prediction={prediction!r}; use one of {PREDICTIONS}")


def ddim_timesteps(cfg: DiffusionConfig) -> np.ndarray:
  """int32 [inference_steps], decreasing ("leading" spacing, as diffusers' DDIMScheduler)."""
  ratio = cfg.train_steps // cfg.inference_steps
  return (np.arange(cfg.inference_steps) * ratio)[::-1].astype(np.int32)


class Prefix(NamedTuple):
  """Actions a sampled chunk must continue (real-time chunking), in normalized units.

  actions: [B, T_a, D_a], the prefix at the chunk's first positions (anything beyond it).
  weights: [B, T_a] in [0, 1]: with `hard`, the positions > 0 are kept exactly; otherwise each
    position's guidance weight (0 where the chunk is free).
  """

  actions: jax.Array
  weights: jax.Array


# Real-time chunking's cap on the guidance weight (Black et al. 2025 use 5).
GUIDANCE_MAX = 5.0


def inpaint(prefix: Prefix, x_BxAxE, noised_BxAxE):
  """x with the prefix positions (weight > 0) replaced by the prefix noised to x's time."""
  return jnp.where(prefix.weights[..., None] > 0, noised_BxAxE, x_BxAxE)


def pull_toward(prefix: Prefix, x0_fn: Callable, x_BxAxE):
  """Real-time chunking's guidance direction, before its weight.

  Args:
    x0_fn: x_t -> (the predicted clean chunk x0_hat, aux), differentiable in x_t.
  Returns:
    (x0_hat, the VJP of weights * (prefix - x0_hat) through x0_fn at x_t: the direction of x_t
    that moves x0_hat toward the prefix, aux).
  """
  x0, vjp, aux = jax.vjp(x0_fn, x_BxAxE, has_aux=True)
  (grad,) = vjp(prefix.weights[..., None] * (prefix.actions - x0))
  return x0, grad, aux


def ddim_sample(
  eps_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
  noise,
  cfg: DiffusionConfig,
  prefix: Prefix | None = None,
  hard: bool = False,
  guidance_max: float = GUIDANCE_MAX,
  clean: bool = False,
):
  """Deterministic DDIM (eta = 0) from `noise` [B, T_a, D_a] to x_0.

  Args:
    eps_fn: (x_t [B, T_a, D_a], t [] int32, i [] int32) -> predicted noise of the same shape
      (the predicted x_0 with `cfg.prediction="sample"`, the velocity sqrt(a_t) eps -
      sqrt(1 - a_t) x_0 with "v_prediction");
      i is the step's index in `ddim_timesteps` (the scan carries it, so a caller indexes its
      per-step tables, e.g. the time token's keys/values, without searching for t).
    noise: the initial sample x_T.
    prefix: None samples freely (the code path is then exactly the unconditioned one). With
      `hard`, inpainting: before every step the prefix positions of x_t are replaced by the prefix
      noised to that step with the initial noise, so x_0 holds the prefix exactly there. Without
      it, real-time chunking's guidance (pseudo-inverse guidance on the predicted x_0): the
      noise prediction is corrected by the VJP of the weighted error weights * (prefix - x0_hat)
      through x0_hat(x_t), scaled by min(guidance_max * a_t, 1) / sqrt(1 - a_t), i.e. x0_hat moves
      toward the prefix by at most `guidance_max` times its error. With `clean` (a policy trained
      for it, models/prefix_training.py): the prefix positions of x_t hold the clean prefix
      before every step and after the last, as in training (no guidance, `hard` ignored).
  Returns:
    x_0 [B, T_a, D_a], clipped to [-clip_sample, clip_sample] when clip_sample > 0 (a hard or
    clean prefix is kept as given).
  """
  acp = np.cumprod(1.0 - betas(cfg))
  ts = ddim_timesteps(cfg)
  ratio = cfg.train_steps // cfg.inference_steps
  a_t = acp[ts].astype(np.float32)
  a_prev = np.where(ts - ratio >= 0, acp[np.maximum(ts - ratio, 0)], 1.0).astype(np.float32)

  prediction = check_prediction(cfg)

  def predict(x, t, i, at):  # -> (x0_hat, eps_hat), from whichever the denoiser gives
    return x0_and_eps(prediction, eps_fn(x, t, i), x, at)

  def guided(x, t, i, at):
    _, grad, eps = pull_toward(prefix, lambda x: predict(x, t, i, at), x)
    eps = eps - jnp.sqrt(at) * jnp.minimum(guidance_max, jax.lax.rsqrt(at * (1.0 - at))) * grad
    return (x - jnp.sqrt(1.0 - at) * eps) / jnp.sqrt(at), eps

  clean = clean and prefix is not None
  hard = (hard or clean) and prefix is not None

  def keep(x, a):  # the prefix noised to a (the same noise all along, as DDIM's trajectory)
    if clean:  # at noise level zero, as training-time RTC trained it
      return inpaint(prefix, x, jnp.broadcast_to(prefix.actions, x.shape))
    return inpaint(prefix, x, jnp.sqrt(a) * prefix.actions + jnp.sqrt(1.0 - a) * noise)

  def step(x, inputs):
    i, t, at, ap = inputs
    soft = prefix is not None and not hard
    x0, eps = guided(x, t, i, at) if soft else predict(x, t, i, at)
    if cfg.clip_sample > 0:
      # As diffusers' default (use_clipped_model_output=False): the direction term keeps eps.
      x0 = jnp.clip(x0, -cfg.clip_sample, cfg.clip_sample)
      if soft:  # but a guided eps may push x0 far out: keep the two consistent
        eps = (x - jnp.sqrt(at) * x0) / jnp.sqrt(1.0 - at)
    x = jnp.sqrt(ap) * x0 + jnp.sqrt(1.0 - ap) * eps
    return (keep(x, ap) if hard else x), None

  x_T = keep(noise, a_t[0]) if hard else noise
  index = jnp.arange(len(ts), dtype=jnp.int32)
  x0, _ = jax.lax.scan(step, x_T, (index, jnp.asarray(ts), jnp.asarray(a_t), jnp.asarray(a_prev)))
  return x0
