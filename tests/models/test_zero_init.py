"""The zero-init invariance of the control branch, each fact of DESIGN.md asserted on its own."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from controlvla_jax.models import config as mc, policy as policy_lib
from controlvla_jax.training import merge

# The tiny policy with one ViT block on 32 px frames: the same branch and decoder, faster built.
BASE = mc.tiny(vision=dataclasses.replace(mc.TINY_VISION, image_size=32, depth=1))


def _expert_from(pretrained, zero_init=True, seed=1):
  """The fine-tuning start: a branch-equipped policy holding the pre-trained weights."""
  expert = policy_lib.create(BASE.with_object_branch(zero_init=zero_init), jax.random.key(seed))
  graphdef, fresh = nnx.split(expert)
  merged, from_init = merge.merge_pretrained(
    fresh, nnx.state(pretrained), policy_lib.OBJECT_BRANCH_PATTERN
  )
  assert from_init and all(policy_lib.OBJECT_BRANCH_PATTERN.search(p) for p in from_init)
  return nnx.merge(graphdef, merged)


@pytest.fixture(scope="module")
def models():
  pretrained = policy_lib.create(BASE, jax.random.key(0))
  return pretrained, _expert_from(pretrained)


@pytest.fixture(scope="module")
def batch():
  b = BASE.with_object_branch().fake_batch(batch_size=2, seed=3)
  masks = b.observation.object_masks
  assert masks.any(axis=(-2, -1)).sum() > 0, "the test needs non-empty masks"
  return jax.tree.map(jnp.asarray, b)


_JITS = {}


def _jit(model, name, method):
  """`method(model, *args)` jitted once per graph and `name` (one compile for every test that
  runs the same model, whatever its parameters, the same way)."""
  graphdef, state = nnx.split(model)
  if (graphdef, name) not in _JITS:
    _JITS[graphdef, name] = jax.jit(lambda s, *a: method(nnx.merge(graphdef, s), *a))
  return lambda *a: _JITS[graphdef, name](state, *a)


def _loss(model, batch, rng):
  return _jit(model, "loss", lambda m, b, r: m.compute_loss(b, r))(batch, rng)


def _sample(model, obs, rng):
  return _jit(model, "sample", lambda m, o, r: m.sample_actions(o, r))(obs, rng)


def test_loss_and_actions_equal_pretrained_bitwise(models, batch):
  pretrained, expert = models
  rng = jax.random.key(7)
  # compute_loss runs with dropout on: the same rng must give the same masks in both models.
  base_obs = batch.observation.replace(object_masks=None)
  l_pre = _loss(pretrained, batch.replace(observation=base_obs), rng)
  l_exp = _loss(expert, batch, rng)
  assert np.asarray(l_pre).tobytes() == np.asarray(l_exp).tobytes(), (l_pre, l_exp)
  a_pre = _sample(pretrained, base_obs, rng)
  a_exp = _sample(expert, batch.observation, rng)
  np.testing.assert_array_equal(np.asarray(a_pre), np.asarray(a_exp))


def test_object_tokens_are_nonzero_and_reach_the_branch(models, batch):
  _, expert = models
  tokens = _jit(expert, "objects", lambda m, masks: m.object_encoder(masks))(
    batch.observation.object_masks[:, -1]
  )
  cfg = BASE.with_object_branch()
  assert tokens.shape == (2, cfg.control_length - 1, BASE.denoiser.width)
  assert float(jnp.abs(tokens).min(axis=-1).max()) > 0


def test_branch_adds_no_output_projection(models):
  """The control stream goes through the pre-trained `out`: the branch adds K_z, V_z only."""
  pretrained, expert = models
  pre = {"/".join(map(str, p)) for p, _ in nnx.to_flat_state(nnx.state(pretrained, nnx.Param))}
  exp = {"/".join(map(str, p)) for p, _ in nnx.to_flat_state(nnx.state(expert, nnx.Param))}
  added = {p for p in exp - pre if "/cross_attn/" in p}
  assert added == {
    f"denoiser/layers/{i}/cross_attn/{m}/{w}"
    for i in range(BASE.denoiser.depth)
    for m in ("key_z", "value_z")
    for w in ("kernel", "bias")
  }


def _grads(model, batch, rng):
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  return _grad_fn(graphdef)(params, rest, batch, rng)


_GRAD_FNS = {}


def _grad_fn(graphdef):
  if graphdef not in _GRAD_FNS:
    loss = lambda p, rest, b, r: nnx.merge(graphdef, p, rest).compute_loss(b, r)
    _GRAD_FNS[graphdef] = jax.jit(jax.grad(loss))
  return _GRAD_FNS[graphdef]


def _control_leaves(state, name):
  return [
    v[...]
    for path, v in nnx.to_flat_state(state)
    if name in [str(k) for k in path] and str(path[-1]) == "kernel"
  ]


def test_gradients_and_updates_of_kz_vz(models, batch):
  _, expert = models
  model = nnx.clone(expert)
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  g0 = _grads(model, batch, jax.random.key(0))
  assert all(float(jnp.abs(g).max()) > 0 for g in _control_leaves(g0, "value_z"))
  assert all(float(jnp.abs(g).max()) == 0 for g in _control_leaves(g0, "key_z"))

  tx = optax.adamw(1e-3, b1=0.95, b2=0.999, weight_decay=1e-6)

  @jax.jit
  def update(params, opt_state, g):
    updates, opt_state = tx.update(g, opt_state, params)
    return optax.apply_updates(params, updates), opt_state

  opt_state = tx.init(params)
  history = [params]
  for step in range(2):
    g = g0 if step == 0 else _grads(nnx.merge(graphdef, params, rest), batch, jax.random.key(step))
    params, opt_state = update(params, opt_state, g)
    history.append(params)

  moved = lambda a, b, name: [
    bool(jnp.any(x != y))
    for x, y in zip(_control_leaves(a, name), _control_leaves(b, name), strict=True)
  ]
  assert all(moved(history[0], history[1], "value_z")), "V_z must move at step 1"
  assert not any(moved(history[0], history[1], "key_z")), "K_z must not move at step 1"
  assert all(moved(history[0], history[2], "key_z")), "K_z must move by step 2"


def test_random_init_switch_changes_outputs(models, batch):
  pretrained, expert = models
  noisy = _expert_from(pretrained, zero_init=False)
  assert all(float(jnp.abs(k).max()) > 0 for k in _control_leaves(nnx.state(noisy), "key_z"))
  # the switch is only the branch's init: its weights in the expert's graph run the same program
  noisy = nnx.merge(nnx.graphdef(expert), nnx.state(noisy))
  rng = jax.random.key(7)
  a_exp = _sample(expert, batch.observation, rng)
  a_rand = _sample(noisy, batch.observation, rng)
  assert float(jnp.abs(a_exp - a_rand).max()) > 1e-4
  assert float(jnp.abs(_loss(expert, batch, rng) - _loss(noisy, batch, rng))) > 0
