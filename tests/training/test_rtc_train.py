"""Training-time real-time chunking (train.rtc_max_delay): the sampled chunk keeps a clean prefix
exactly, the loss reads no prefix position, and rtc_max_delay = 0 is the ordinary step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax import config as config_lib, keys, nnx_utils
from controlvla_jax.models import (
  config as mc,
  denoiser,
  diffusion,
  policy as policy_lib,
  prefix_training,
)
from controlvla_jax.serving import policy as serving_policy, prefix as prefix_lib
from controlvla_jax.training import merge, sharding, state as state_lib, step as step_lib

HEADS = ("diffusion", "flow")
D = 5  # prefix length
# d = 1 has weight exp(-100): every sample draws d = 0 through the prefix machinery
NEVER = dict(rtc_max_delay=1, rtc_delay_distribution="exponential", rtc_delay_scale=0.01)


def _cfg(head: str) -> mc.PolicyConfig:
  return mc.tiny(head=head).with_object_branch()


def _batch(cfg, b=4, seed=1):
  return jax.tree.map(jnp.asarray, cfg.fake_batch(batch_size=b, seed=seed))


def _prefix(cfg, b: int) -> diffusion.Prefix:
  r = np.random.default_rng(5)
  actions = np.zeros((b, cfg.action_horizon, cfg.action_dim), np.float32)
  actions[:, :D] = r.uniform(-0.9, 0.9, (b, D, cfg.action_dim))
  weights = (np.arange(cfg.action_horizon) < D).astype(np.float32)
  return diffusion.Prefix(jnp.asarray(actions), jnp.asarray(np.tile(weights, (b, 1))))


@pytest.mark.parametrize("head", HEADS)
def test_rtc_train_sampler_keeps_the_clean_prefix_exactly(head):
  cfg = _cfg(head)
  graphdef, state = nnx.split(cfg.create(jax.random.key(0)))
  obs = _batch(cfg, 2).observation
  prefix = _prefix(cfg, 2)

  @jax.jit
  def kept_and_free(state):
    model = nnx.merge(graphdef, state)
    kept = model.sample_actions(obs, jax.random.key(3), prefix, clean=True)
    return kept, model.sample_actions(obs, jax.random.key(3))

  kept, free = map(np.asarray, kept_and_free(state))
  np.testing.assert_array_equal(kept[:, :D], np.asarray(prefix.actions[:, :D]))
  assert np.abs(free[:, :D] - kept[:, :D]).max() > 0.1  # the sampler would not have chosen it
  assert np.isfinite(kept).all() and np.abs(kept[:, D:] - free[:, D:]).max() > 0  # conditioned


def test_rtc_train_server_serves_prefixes_clean_and_says_so():
  cfg = _cfg("diffusion")
  make = lambda rtc: serving_policy.ServingPolicy(
    cfg,
    cfg.create(jax.random.key(0)),
    serving_policy.identity_norm_stats(cfg),
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
    rtc_max_delay=rtc,
  )
  trained, ordinary = make(6), make(0)
  assert (trained.metadata["prefix_conditioning"], trained.metadata["rtc_max_delay"]) == (
    "training",
    6,
  )
  assert ordinary.metadata["prefix_conditioning"] == "inference"
  fake = cfg.fake_obs()
  pose = np.zeros((cfg.obs_horizon, cfg.proprio_dim), np.float32)
  pose[:, [3, 7]] = 1.0
  obs = {"image": fake.image[0], "proprio": pose, "instruction": "push"}
  obs["object_masks"] = fake.object_masks[0]
  want = np.asarray(_prefix(cfg, 1).actions[0, :8])
  soft = prefix_lib.PrefixRequest(want, "soft", 3)  # 3 surely run: those are kept
  served = lambda policy, spec: policy.infer(policy.prepare(obs, spec), 4)[0]
  inputs = trained.prepare(obs, soft)
  assert inputs.prefix.mode == "clean" and inputs.prefix.weights.tolist()[:4] == [1, 1, 1, 0]
  assert ordinary.prepare(obs, soft).prefix.mode == "soft"
  actions = trained.infer(inputs, 4)[0]
  np.testing.assert_allclose(actions[:3], want[:3], atol=1e-4, rtol=0)
  assert np.abs(actions[3:8] - want[3:8]).max() > 0.1  # the rest of a soft prefix is not kept
  hard = served(trained, prefix_lib.PrefixRequest(want[:D], "hard", D))
  np.testing.assert_allclose(hard[:D], want[:D], atol=1e-4, rtol=0)


@pytest.mark.parametrize("head", HEADS)
def test_rtc_train_loss_ignores_the_prefix_positions(head):
  cfg = _cfg(head)
  graphdef, state = nnx.split(cfg.create(jax.random.key(0)))
  batch = _batch(cfg)
  spec = prefix_training.PrefixTraining(6)
  keys_B = keys.per_sample(jax.random.key(2), 4)

  @jax.jit
  def parts(state):
    """The loss, and the denoiser's prediction on the training example it is made of."""
    model = nnx.merge(graphdef, state)
    example = model.denoiser.training_example(batch.actions, batch.action_is_pad, keys_B, spec)
    memory, control = model.encode_observation(batch.observation)
    r_drop = keys.split(keys_B, 4)[3]
    cache = model.denoiser.encode_memory(memory, control, rng=keys.fold(r_drop, 0))
    prediction = model.denoiser(example[0], example[1], cache, rng=keys.fold(r_drop, 1))
    losses = model.compute_loss(batch, keys_B, spec), model.compute_loss(batch, keys_B)
    return losses, example, prediction

  (loss, ordinary), (x_t, _, target, positions), prediction = parts(state)
  assert float(loss) != float(ordinary)
  given = np.asarray(prefix_training.given(spec, keys_B, cfg.action_horizon))
  pad = np.asarray(batch.action_is_pad)
  assert 0 < given.sum() < given.size and (np.asarray(positions) == ~given & ~pad).all()
  np.testing.assert_array_equal(np.asarray(x_t)[given], np.asarray(batch.actions)[given])
  mse = lambda p, y: float(denoiser.masked_mse(p, y, positions))
  assert mse(prediction, target) == pytest.approx(float(loss), rel=1e-6)
  at_prefix = jnp.asarray(given)[..., None] * 7.0
  elsewhere = jnp.asarray(~given)[..., None] * 0.5
  assert mse(prediction + at_prefix, target) == mse(prediction, target)
  assert mse(prediction, target - at_prefix) == mse(prediction, target)
  assert mse(prediction + elsewhere, target) != mse(prediction, target)
  assert mse(prediction, target - elsewhere) != mse(prediction, target)
  # normalized by the unmasked positions: an error of 1 everywhere is a loss of 1
  assert mse(target + 1.0, target) == pytest.approx(1.0)


def _run(head: str, steps=2, **train):
  """(params, losses) after `steps` jitted train steps of the tiny fine-tuning config."""
  cfg = config_lib.validate(
    config_lib.ExperimentConfig(
      model=_cfg(head),
      data=config_lib.DataConfig(batch_size=4),
      train=config_lib.TrainConfig(steps=10, **train),
    )
  )
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = state_lib.init_state(setup, state_lib.init_params(cfg, setup))
  step = step_lib.jit_train_step(cfg, setup)
  losses = []
  for i in range(steps):
    state, metrics = step(state, _batch(cfg.model, seed=i))
    losses.append(np.asarray(metrics["loss"]).tobytes())
  return [np.asarray(x).tobytes() for x in jax.tree.leaves(state.trainable)], losses


@pytest.mark.parametrize("head", HEADS)
def test_rtc_train_max_delay_0_is_the_ordinary_step_bit_for_bit(head):
  assert step_lib.rtc_prefix(config_lib.ExperimentConfig()) is None  # rtc_max_delay=0: no prefix
  ordinary = _run(head, rtc_max_delay=0)
  # The prefix machinery, drawing d = 0 for every sample: it takes none of the head's random
  # draws and masks nothing, so two steps give the same losses and parameters bit for bit.
  assert _run(head, **NEVER) == ordinary


def test_rtc_train_grad_accum_weights_micro_batches_by_their_loss_positions():
  cfg = dataclasses.replace(_cfg("diffusion"), object_branch=False)
  exp = config_lib.ExperimentConfig(model=cfg, data=config_lib.DataConfig(batch_size=8))
  setup = state_lib.build(exp, "pretrain", sharding.make_mesh(1))
  state = state_lib.init_state(setup, state_lib.init_params(exp, setup))
  spec = prefix_training.PrefixTraining(12, "exponential", 4.0)
  grads = jax.jit(
    lambda s, b, accum: step_lib.loss_and_grads(setup, s, b, jax.random.key(4), accum, spec),
    static_argnums=2,
  )
  batch = _batch(cfg, 8)
  (l1, g1), (l4, g4) = grads(state, batch, 1), grads(state, batch, 4)
  assert abs(float(l4) - float(l1)) <= 1e-5 * abs(float(l1))
  for x, y in zip(jax.tree.leaves(g4), jax.tree.leaves(g1), strict=True):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)


def test_rtc_train_loss_keeps_the_zero_init_invariance():
  """With the branch at zero init, the expert's prefix-trained loss is the pre-trained one's."""
  base = mc.tiny()
  pretrained = base.create(jax.random.key(0))
  graphdef, fresh = nnx.split(base.with_object_branch().create(jax.random.key(1)))
  merged, _ = merge.merge_pretrained(fresh, nnx.state(pretrained), policy_lib.OBJECT_BRANCH_PATTERN)
  expert = nnx.merge(graphdef, merged)
  batch = _batch(base.with_object_branch())
  spec = prefix_training.PrefixTraining(6)
  rng = jax.random.key(7)
  plain = batch.replace(observation=batch.observation.replace(object_masks=None))
  jitted = lambda model: nnx_utils.module_jit(model.compute_loss, static_argnames="prefix")
  l_pre = jitted(pretrained)(plain, rng, prefix=spec)
  l_exp = jitted(expert)(batch, rng, prefix=spec)
  assert np.asarray(l_pre).tobytes() == np.asarray(l_exp).tobytes()


def test_rtc_train_max_delay_must_leave_actions_to_train_on():
  with pytest.raises(config_lib.UserError, match="rtc_max_delay"):
    config_lib.validate(config_lib.ExperimentConfig(train=config_lib.TrainConfig(rtc_max_delay=16)))
  with pytest.raises(config_lib.UserError, match="rtc_delay_distribution"):
    config_lib.TrainConfig(rtc_max_delay=2, rtc_delay_distribution="poisson")
  p = prefix_training.PrefixTraining(4, "exponential", 1.0).probabilities()
  assert p.sum() == pytest.approx(1.0) and (np.diff(p) < 0).all()
