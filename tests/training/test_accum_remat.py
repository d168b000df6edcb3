"""Gradient accumulation and rematerialization change memory, not the step's result."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.models import config as mc
from controlvla_jax.training import sharding, state as state_lib, step as step_lib


def _setup(model, batch_size=64, accum=1, mode="full"):
  cfg = config_lib.ExperimentConfig(
    model=model,
    finetune=config_lib.FinetuneConfig(mode=mode),
    data=config_lib.DataConfig(batch_size=batch_size),
    train=config_lib.TrainConfig(steps=10, grad_accum=accum),
  )
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  return cfg, setup, state_lib.init_state(setup, state_lib.init_params(cfg, setup))


def _grads(setup, state, batch, accum):
  fn = jax.jit(lambda s, b: step_lib.loss_and_grads(setup, s, b, jax.random.key(4), accum))
  return jax.device_get(fn(state, batch))


def _assert_trees_close(a, b, atol, rtol=0.0):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=rtol)


@pytest.fixture(scope="module")
def batch64():
  cfg = mc.tiny().with_object_branch()
  b = cfg.fake_batch(batch_size=64, seed=2)
  pad = np.zeros_like(b.action_is_pad)
  pad[::3, -5:] = True  # micro-batches with unequal numbers of real actions
  return jax.tree.map(jnp.asarray, dataclasses.replace(b, action_is_pad=pad))


def test_grad_accum_4_at_16_equals_batch_64(batch64):
  model = mc.tiny().with_object_branch()
  _, setup, state = _setup(model)
  loss1, g1 = _grads(setup, state, batch64, 1)
  loss4, g4 = _grads(setup, state, batch64, 4)
  assert abs(float(loss4) - float(loss1)) <= 1e-5 * abs(float(loss1))
  _assert_trees_close(g4, g1, atol=1e-5)
  assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g1)) > 1e-3  # not vacuous


def test_grad_accum_train_step_matches(batch64):
  """The jitted step reads train.grad_accum (a smaller batch here: the test is about wiring)."""
  model = mc.tiny().with_object_branch()
  batch16 = jax.tree.map(lambda x: x[:16], batch64)
  outs = []
  for accum in (1, 4):
    cfg, setup, state = _setup(model, batch_size=16, accum=accum)
    new, metrics = step_lib.jit_train_step(cfg, setup)(state, batch16)
    outs.append((jax.device_get(new.trainable), jax.device_get(metrics)))
  (p1, m1), (p4, m4) = outs
  np.testing.assert_allclose(m4["loss"], m1["loss"], rtol=1e-5)
  np.testing.assert_allclose(m4["grad_norm"], m1["grad_norm"], rtol=1e-5)
  _assert_trees_close(p4, p1, atol=1e-6)


def test_grad_accum_must_divide_the_batch():
  with pytest.raises(config_lib.UserError, match="grad_accum"):
    config_lib.validate(
      config_lib.ExperimentConfig(
        data=config_lib.DataConfig(batch_size=6), train=config_lib.TrainConfig(grad_accum=4)
      )
    )


@pytest.mark.parametrize("policy", ["full", "dots"])
def test_remat_gives_the_same_gradients(policy):
  model = mc.tiny().with_object_branch()
  batch = jax.tree.map(jnp.asarray, model.fake_batch(batch_size=4, seed=1))
  _, setup, state = _setup(model, batch_size=4)
  loss0, g0 = _grads(setup, state, batch, 1)
  _, setup_r, _ = _setup(model.replace(remat=policy), batch_size=4)
  loss_r, g_r = _grads(setup_r, state, batch, 1)
  jaxpr = jax.make_jaxpr(lambda s, b: step_lib.loss_and_grads(setup_r, s, b, jax.random.key(4)))
  # one rematerialized call per ViT block and decoder layer
  assert str(jaxpr(state, batch)).count("remat2[") == model.vision.depth + model.denoiser.depth
  assert abs(float(loss_r) - float(loss0)) <= 1e-6
  _assert_trees_close(g_r, g0, atol=1e-6)
