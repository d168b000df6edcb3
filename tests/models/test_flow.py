"""The flow-matching head (model.head = "flow"): its Euler sampler and RTC guidance on known
fields, the zero-init invariance as for diffusion, a loss that falls, and prefix conditioning."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from controlvla_jax.errors import UserError
from controlvla_jax.models import config as mc, denoiser, diffusion, flow, policy as policy_lib
from controlvla_jax.training import merge

# The tiny flow policy with one ViT block on 32 px frames: the same head, branch and decoder.
BASE = mc.tiny(head="flow", vision=dataclasses.replace(mc.TINY_VISION, image_size=32, depth=1))
FLOW = BASE.flow


def _chunk(seed, shape=(2, 16, 10), scale=1.0):
  return jnp.asarray(scale * np.random.default_rng(seed).standard_normal(shape), jnp.float32)


# --- the sampler on known fields --------------------------------------------------------------


def test_euler_on_the_straight_path_reaches_its_exact_endpoint():
  x0, noise = _chunk(0, scale=0.5), _chunk(1)
  # (x - x0) / t is linear in x and its flow from noise at t = 1 is t * noise + (1 - t) * x0: a
  # straight line, which Euler follows exactly, so a wrong time grid or step size misses x0.
  linear = jax.jit(lambda n: flow.euler_sample(lambda x, t, i: (x - x0) / t, n, FLOW))
  np.testing.assert_allclose(np.asarray(linear(noise)), np.asarray(x0), atol=2e-6, rtol=0)
  constant = flow.euler_sample(lambda x, t, i: noise - x0, noise, FLOW)
  np.testing.assert_allclose(np.asarray(constant), np.asarray(x0), atol=2e-6, rtol=0)


def test_euler_runs_euler_steps_from_one_to_zero():
  times = flow.euler_times(FLOW)
  assert len(times) == FLOW.euler_steps + 1 and times[0] == 1.0 and times[-1] == 0.0
  np.testing.assert_allclose(np.diff(times), -1.0 / FLOW.euler_steps, rtol=1e-6)
  # v = 1 everywhere: the chunk moves by -1 in total, whatever the number of steps.
  out = flow.euler_sample(lambda x, t, i: jnp.ones_like(x), jnp.zeros((1, 4, 2)), FLOW)
  np.testing.assert_allclose(np.asarray(out), -1.0, atol=1e-6)


def test_guidance_weight_is_rtcs_clipped_at_beta():
  w = np.asarray(flow.guidance_weight(jnp.array([1.0, 0.9, 0.5, 0.1, 0.0]), 5.0))
  # (t^2 + (1 - t)^2) / (t (1 - t)): 2 at t = 0.5, 0.82 / 0.09 = 9.1 -> 5 near the ends.
  np.testing.assert_allclose(w, [5.0, 5.0, 2.0, 5.0, 5.0], rtol=1e-6)
  assert float(flow.guidance_weight(0.3, 100.0)) == pytest.approx(0.58 / 0.21, rel=1e-6)


def _prefix(p=6, shape=(2, 16, 10)):
  weights = np.zeros(shape[:2], np.float32)
  weights[:, :p] = 1.0
  return diffusion.Prefix(_chunk(5, shape, 0.5), jnp.asarray(weights))


def test_hard_inpainting_keeps_the_prefix_exactly_on_any_field():
  prefix, noise = _prefix(), _chunk(1)
  out = flow.euler_sample(lambda x, t, i: 0.3 * x - 1.0, noise, FLOW, prefix, hard=True)
  np.testing.assert_array_equal(np.asarray(out[:, :6]), np.asarray(prefix.actions[:, :6]))
  free = flow.euler_sample(lambda x, t, i: 0.3 * x - 1.0, noise, FLOW)
  np.testing.assert_array_equal(np.asarray(out[:, 6:]), np.asarray(free[:, 6:]))  # a local field


def test_soft_guidance_pulls_a_field_that_ignores_the_prefix():
  prefix, noise = _prefix(), _chunk(1)
  target = _chunk(2, scale=0.5)
  # A constant field: free, it lands on `target`; its predicted endpoint x - t v moves with x
  # one to one, so the guidance shrinks its error to the prefix by (1 - w(t) / n) every step.
  field = lambda x, t, i: noise - target
  free = flow.euler_sample(field, noise, FLOW)
  soft = flow.euler_sample(field, noise, FLOW, prefix)
  err = lambda a: float(jnp.abs(a[:, :6] - prefix.actions[:, :6]).mean())
  assert err(soft) < 0.05 * err(free), (err(soft), err(free))
  np.testing.assert_allclose(np.asarray(soft[:, 6:]), np.asarray(target[:, 6:]), atol=1e-5)


# --- the policy: the zero-init branch, training, prefixes -------------------------------------


_JITS = {}


def _jit(model, name, method):
  """`method(model, *args)` jitted once per graph and `name` (so tests that run the same model
  the same way share one compile)."""
  graphdef, state = nnx.split(model)
  if (graphdef, name) not in _JITS:
    _JITS[graphdef, name] = jax.jit(lambda s, *a: method(nnx.merge(graphdef, s), *a))
  return lambda *a: _JITS[graphdef, name](state, *a)


def _loss(model, batch, rng):
  return _jit(model, "loss", lambda m, b, r: m.compute_loss(b, r))(batch, rng)


def _sample(model, obs, rng, prefix=None, hard=False):
  sample = lambda m, o, r, p: m.sample_actions(o, r, p, hard)
  return _jit(model, ("sample", prefix is None, hard), sample)(obs, rng, prefix)


@pytest.fixture(scope="module")
def models():
  pretrained = policy_lib.create(BASE, jax.random.key(0))
  expert = policy_lib.create(BASE.with_object_branch(), jax.random.key(1))
  graphdef, fresh = nnx.split(expert)
  merged, from_init = merge.merge_pretrained(
    fresh, nnx.state(pretrained), policy_lib.OBJECT_BRANCH_PATTERN
  )
  assert from_init and all(policy_lib.OBJECT_BRANCH_PATTERN.search(p) for p in from_init)
  return pretrained, nnx.merge(graphdef, merged)


@pytest.fixture(scope="module")
def batch():
  b = BASE.with_object_branch().fake_batch(batch_size=2, seed=3)
  assert b.observation.object_masks.any(axis=(-2, -1)).sum() > 0, "the test needs non-empty masks"
  return jax.tree.map(jnp.asarray, b)


def test_the_flow_head_is_a_config_switch():
  flow_times = denoiser.action_head(BASE).step_times
  np.testing.assert_allclose(flow_times, np.linspace(1, 0.1, 10), rtol=1e-6)
  assert denoiser.action_head(mc.tiny()).step_times.tolist() == list(range(45, -1, -3))
  with pytest.raises(UserError, match="model.head"):
    mc.tiny(head="ddpm")


def test_flow_loss_and_actions_equal_pretrained_bitwise(models, batch):
  pretrained, expert = models
  rng = jax.random.key(7)
  base_obs = batch.observation.replace(object_masks=None)
  l_pre = _loss(pretrained, batch.replace(observation=base_obs), rng)
  l_exp = _loss(expert, batch, rng)
  assert np.asarray(l_pre).tobytes() == np.asarray(l_exp).tobytes(), (l_pre, l_exp)
  a_pre = _sample(pretrained, base_obs, rng)
  a_exp = _sample(expert, batch.observation, rng)
  np.testing.assert_array_equal(np.asarray(a_pre), np.asarray(a_exp))
  # and the flow head is not the diffusion one in disguise: another loss, other actions
  diffusion_model = nnx.merge(
    nnx.graphdef(
      nnx.eval_shape(lambda: policy_lib.create(BASE.replace(head="diffusion"), jax.random.key(0)))
    ),
    nnx.state(pretrained),
  )
  assert float(jnp.abs(_sample(diffusion_model, base_obs, rng) - a_pre).max()) > 1e-3


def _control_kernels(state, name):
  return [
    v[...]
    for path, v in nnx.to_flat_state(state)
    if name in [str(k) for k in path] and str(path[-1]) == "kernel"
  ]


@pytest.fixture(scope="module")
def training(models, batch):
  """The expert's parameters, its jitted (loss, grads) on the batch and a jitted AdamW update:
  compiled once for the tests that train."""
  _, expert = models
  graphdef, params, rest = nnx.split(nnx.clone(expert), nnx.Param, ...)
  loss = lambda p, r, k: nnx.merge(graphdef, p, r).compute_loss(batch, k)
  loss_and_grads = jax.jit(jax.value_and_grad(loss))
  tx = optax.adamw(1e-3, b1=0.95, b2=0.999, weight_decay=1e-6)

  @jax.jit
  def update(params, opt_state, grads):
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state

  return params, lambda p, k: loss_and_grads(p, rest, k), tx.init, update


def test_flow_gradients_and_updates_of_kz_vz(training):
  params, loss_and_grads, init, update = training
  _, g0 = loss_and_grads(params, jax.random.key(0))
  assert all(float(jnp.abs(g).max()) > 0 for g in _control_kernels(g0, "value_z"))
  assert all(float(jnp.abs(g).max()) == 0 for g in _control_kernels(g0, "key_z"))
  opt_state, history = init(params), [params]
  for step in range(2):
    grads = g0 if step == 0 else loss_and_grads(params, jax.random.key(step))[1]
    params, opt_state = update(params, opt_state, grads)
    history.append(params)
  moved = lambda a, b, name: [
    bool(jnp.any(x != y))
    for x, y in zip(_control_kernels(a, name), _control_kernels(b, name), strict=True)
  ]
  assert all(moved(history[0], history[1], "value_z")), "V_z must move at step 1"
  assert not any(moved(history[0], history[1], "key_z")), "K_z must not move at step 1"
  assert all(moved(history[0], history[2], "key_z")), "K_z must move by step 2"


def test_a_tiny_flow_policy_fits_a_fixed_batch(training):
  params, loss_and_grads, init, update = training
  opt_state, losses = init(params), []
  for i in range(40):  # a fresh t and noise every step: the loss falls on average, not each step
    loss, grads = loss_and_grads(params, jax.random.key(i % 4))
    params, opt_state = update(params, opt_state, grads)
    losses.append(float(loss))
  assert np.isfinite(losses).all()
  assert np.mean(losses[-8:]) < 0.5 * np.mean(losses[:4]), losses


def test_flow_hard_prefix_is_kept_and_soft_pulls_the_overlap(models, batch):
  _, expert = models
  obs, rng = batch.observation, jax.random.key(4)
  prefix = _prefix(6)
  hard = _sample(expert, obs, rng, prefix, True)
  np.testing.assert_allclose(np.asarray(hard[:, :6]), np.asarray(prefix.actions[:, :6]), atol=1e-4)
  free = _sample(expert, obs, rng)
  soft = _sample(expert, obs, rng, prefix, False)
  err = lambda a: float(jnp.abs(a[:, :6] - prefix.actions[:, :6]).mean())
  assert err(free) > 0.1 and err(soft) < 0.5 * err(free), (err(soft), err(free))
  assert np.isfinite(np.asarray(soft)).all()
