"""Gradient accumulation and rematerialization change memory, not the step's result."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.models import config as mc
from controlvla_jax.training import sharding, state as state_lib, step as step_lib

# The tiny policy with one ViT block on 32 px frames (compiles in a fraction of the time); the
# decoder keeps its two layers, so "one remat per layer" is told apart from "one per stack".
MODEL = mc.tiny(vision=dataclasses.replace(mc.TINY_VISION, image_size=32, depth=1))
MODEL = MODEL.with_object_branch()
BATCH = 8  # 4 micro-batches of 2


def _setup(model, accum=1):
  cfg = config_lib.ExperimentConfig(
    model=model,
    data=config_lib.DataConfig(batch_size=BATCH),
    train=config_lib.TrainConfig(steps=10, grad_accum=accum),
  )
  return cfg, state_lib.build(cfg, "finetune", sharding.make_mesh(1))


def _grads(setup, state, batch, accum):
  """loss_and_grads with the key the train step draws at step 0 (so its results compare), and
  the jaxpr it was compiled from (traced once for both)."""
  rng = jax.random.fold_in(jax.random.key(config_lib.TrainConfig().seed), 0)
  traced = jax.jit(lambda s, b: step_lib.loss_and_grads(setup, s, b, rng, accum)).trace(
    state, batch
  )
  return str(traced.jaxpr), jax.device_get(traced.lower().compile()(state, batch))


def _scans_of_4(jaxpr: str) -> int:
  return len(re.findall(r"\blength=4\b", jaxpr))


def _assert_trees_close(a, b, atol, rtol=0.0):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=rtol)


@pytest.fixture(scope="module")
def batch():
  b = MODEL.fake_batch(batch_size=BATCH, seed=2)
  pad = np.zeros_like(b.action_is_pad)
  pad[::3, -5:] = True  # micro-batches (samples i, i + 4) with unequal numbers of real actions
  return jax.tree.map(jnp.asarray, dataclasses.replace(b, action_is_pad=pad))


@pytest.fixture(scope="module")
def whole_batch(batch):
  """The setup, the initial state and the whole batch's (loss, grads) in one pass: what every
  other way of computing them is compared with."""
  cfg, setup = _setup(MODEL)
  state = state_lib.init_state(setup, state_lib.init_params(cfg, setup))
  jaxpr, loss_and_grads = _grads(setup, state, batch, 1)
  return setup, state, loss_and_grads, jaxpr


def test_grad_accum_4_micro_batches_equal_the_whole_batch(batch, whole_batch):
  setup, state, (loss1, g1), _ = whole_batch
  _, (loss4, g4) = _grads(setup, state, batch, 4)
  assert abs(float(loss4) - float(loss1)) <= 1e-5 * abs(float(loss1))
  _assert_trees_close(g4, g1, atol=1e-5)
  assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g1)) > 1e-3  # not vacuous


def test_grad_accum_train_step_matches(batch, whole_batch):
  """The jitted step reads train.grad_accum: with 4 micro-batches it scans over them, and its
  loss, gradient norm and new weights are those of one optimizer step on the whole batch."""
  _, state, (loss1, g1), whole_jaxpr = whole_batch
  cfg, setup = _setup(MODEL, accum=4)
  copy = jax.tree.map(jnp.copy, state)  # the step donates its state
  traced = step_lib.jit_train_step(cfg, setup).trace(copy, batch)
  assert _scans_of_4(str(traced.jaxpr)) == _scans_of_4(whole_jaxpr) + 1
  update = jax.jit(
    lambda s, g: optax.apply_updates(s.trainable, setup.tx.update(g, s.opt_state, s.trainable)[0])
  )
  p1 = jax.device_get(update(state, g1))
  new, m4 = traced.lower().compile()(copy, batch)
  np.testing.assert_allclose(m4["loss"], loss1, rtol=1e-5)
  np.testing.assert_allclose(m4["grad_norm"], optax.tree.norm(g1), rtol=1e-5)
  _assert_trees_close(jax.device_get(new.trainable), p1, atol=1e-6)


def test_grad_accum_must_divide_the_batch():
  with pytest.raises(config_lib.UserError, match="grad_accum"):
    config_lib.validate(
      config_lib.ExperimentConfig(
        data=config_lib.DataConfig(batch_size=6), train=config_lib.TrainConfig(grad_accum=4)
      )
    )


@pytest.mark.parametrize("policy", ["full", "dots"])
def test_remat_gives_the_same_gradients(batch, whole_batch, policy):
  _, state, (loss0, g0), _ = whole_batch
  model = MODEL.replace(remat=policy)
  jaxpr, (loss_r, g_r) = _grads(_setup(model)[1], state, batch, 1)
  # one rematerialized call per ViT block and decoder layer
  assert jaxpr.count("remat2[") == model.vision.depth + model.denoiser.depth
  assert abs(float(loss_r) - float(loss0)) <= 1e-6
  _assert_trees_close(g_r, g0, atol=1e-6)
