import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


SAMPLE = dataclasses.replace(CFG, prediction="sample")


def test_sample_prediction_with_oracle_x0_lands_on_it():
  # A denoiser that predicts the clean chunk itself: every DDIM step re-noises toward it, and the
  # last step (a_prev = 1) returns it, from any starting noise.
  rng = np.random.default_rng(1)
  x0 = jnp.asarray(rng.uniform(-0.9, 0.9, (2, 16, 10)), jnp.float32)
  noise = jnp.asarray(rng.standard_normal((2, 16, 10)), jnp.float32)
  out = jax.jit(lambda n: diffusion.ddim_sample(lambda x, t, i: x0, n, SAMPLE))(noise)
  np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=1e-5)
  # The same oracle read as a noise prediction goes elsewhere: the switch is what changed.
  other = diffusion.ddim_sample(lambda x, t, i: x0, noise, CFG)
  assert float(jnp.abs(other - x0).max()) > 0.1


def test_training_target_follows_the_prediction():
  x0 = jnp.full((3, 16, 10), 0.5, jnp.float32)
  k = jax.random.split(jax.random.key(0), 3)
  x_eps, t_eps, target_eps = diffusion.training_example(CFG, x0, k, k, k)
  x_s, t_s, target_s = diffusion.training_example(SAMPLE, x0, k, k, k)
  np.testing.assert_array_equal(np.asarray(x_eps), np.asarray(x_s))  # the same noised input
  np.testing.assert_array_equal(np.asarray(target_s), np.asarray(x0))
  assert float(jnp.abs(target_eps - x0).max()) > 0.5
  with pytest.raises(ValueError, match="prediction"):
    diffusion.training_example(dataclasses.replace(CFG, prediction="v"), x0, k, k, k)


VPRED = dataclasses.replace(CFG, prediction="v_prediction")


def test_v_prediction_target_and_oracle_sampler_agree():
  # The training target is the velocity of the same noised input; a denoiser that returns the
  # true velocity of x_t at every step makes deterministic DDIM land on x0.
  rng = np.random.default_rng(2)
  x0 = jnp.asarray(rng.uniform(-0.9, 0.9, (3, 16, 10)), jnp.float32)
  k = jax.random.split(jax.random.key(0), 3)
  x_t, t, target = diffusion.training_example(
    dataclasses.replace(VPRED, input_perturbation=0.0), x0, k, k, k
  )
  a = jnp.asarray(diffusion.Schedule.create(CFG).alphas_cumprod, jnp.float32)[t][:, None, None]
  eps = (x_t - jnp.sqrt(a) * x0) / jnp.sqrt(1 - a)
  np.testing.assert_allclose(target, jnp.sqrt(a) * eps - jnp.sqrt(1 - a) * x0, atol=1e-5)
  # x0 = sqrt(a) x_t - sqrt(1 - a) v recovers the clean chunk from the target.
  np.testing.assert_allclose(jnp.sqrt(a) * x_t - jnp.sqrt(1 - a) * target, x0, atol=1e-5)

  acp = jnp.asarray(diffusion.Schedule.create(CFG).alphas_cumprod, jnp.float32)
  noise = jnp.asarray(rng.standard_normal((3, 16, 10)), jnp.float32)

  def oracle(x, t, i):  # the velocity that x_t implies for this x0
    at = acp[t]
    e = (x - jnp.sqrt(at) * x0) / jnp.sqrt(1 - at)
    return jnp.sqrt(at) * e - jnp.sqrt(1 - at) * x0

  out = jax.jit(lambda n: diffusion.ddim_sample(oracle, n, VPRED))(noise)
  np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=1e-4)


@pytest.mark.parametrize("prediction", diffusion.PREDICTIONS)
def test_x0_and_eps_inverts_each_target(prediction):
  r = np.random.default_rng(0)
  x0, eps = r.normal(size=(2, 16, 7)), r.normal(size=(2, 16, 7))
  a = 0.37
  x_t = np.sqrt(a) * x0 + np.sqrt(1 - a) * eps
  out = {"epsilon": eps, "sample": x0, "v_prediction": np.sqrt(a) * eps - np.sqrt(1 - a) * x0}
  got_x0, got_eps = diffusion.x0_and_eps(prediction, out[prediction], x_t, a)
  np.testing.assert_allclose(got_x0, x0, atol=1e-5)
  np.testing.assert_allclose(got_eps, eps, atol=1e-5)
  with pytest.raises(ValueError, match="prediction"):
    diffusion.x0_and_eps("x_start", out[prediction], x_t, a)
