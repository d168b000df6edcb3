import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax.models import diffusion
from controlvla_jax.models.config import DiffusionConfig

CFG = DiffusionConfig()


def test_cosine_schedule_matches_closed_form():
  acp = diffusion.Schedule.create(CFG).alphas_cumprod
  f = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2
  t = np.arange(1, CFG.train_steps + 1) / CFG.train_steps
  expected = f(t) / f(0)
  # The 0.999 cap on beta only bites at the very last step.
  np.testing.assert_allclose(acp[:-1], expected[:-1], rtol=1e-9)
  assert np.all(np.diff(acp) < 0) and 0 < acp[-1] < 1e-3


def test_ddim_timesteps_leading_spacing():
  ts = diffusion.ddim_timesteps(CFG)
  assert ts.tolist() == list(range(45, -1, -3))


def test_ddim_with_oracle_noise_recovers_x0():
  # If the denoiser predicts the true noise, deterministic DDIM lands exactly on x0.
  rng = np.random.default_rng(0)
  x0 = jnp.asarray(rng.uniform(-0.9, 0.9, (2, 16, 10)), jnp.float32)
  eps = jnp.asarray(rng.standard_normal((2, 16, 10)), jnp.float32)
  acp = jnp.asarray(diffusion.Schedule.create(CFG).alphas_cumprod, jnp.float32)
  t0 = diffusion.ddim_timesteps(CFG)[0]
  x_T = jnp.sqrt(acp[t0]) * x0 + jnp.sqrt(1 - acp[t0]) * eps
  out = jax.jit(lambda n: diffusion.ddim_sample(lambda x, t, i: eps, n, CFG))(x_T)
  np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=2e-4)


def test_clip_sample_bounds_the_output():
  out = diffusion.ddim_sample(lambda x, t, i: -3.0 * x, 5.0 * jnp.ones((1, 4, 2)), CFG)
  assert float(jnp.abs(out).max()) <= CFG.clip_sample + 1e-6
