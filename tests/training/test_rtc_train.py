"""Training-time real-time chunking (train.rtc_max_delay): the sampled chunk keeps a clean prefix
exactly, the loss reads no prefix position, and rtc_max_delay = 0 is the ordinary step."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax import config as config_lib, keys
from controlvla_jax.bench import tasks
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
SPEC = prefix_training.PrefixTraining(6)
# d = 1 has weight exp(-100): every sample draws d = 0 through the prefix machinery
NEVER = dict(rtc_max_delay=1, rtc_delay_distribution="exponential", rtc_delay_scale=0.01)
NEVER_SPEC = prefix_training.PrefixTraining(1, "exponential", 0.01)


@functools.cache
def _model(head: str, branch: bool = False):
  """The tiny policy; with `branch`, the fine-tuning start: the object branch at zero init
  beside the pre-trained (branch-less) weights."""
  pretrained = policy_lib.create(mc.tiny(head=head), jax.random.key(0))
  if not branch:
    return pretrained
  expert = policy_lib.create(mc.tiny(head=head).with_object_branch(), jax.random.key(1))
  graphdef, fresh = nnx.split(expert)
  merged, _ = merge.merge_pretrained(fresh, nnx.state(pretrained), policy_lib.OBJECT_BRANCH_PATTERN)
  return nnx.merge(graphdef, merged)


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
  model = _model(head)
  graphdef, state = nnx.split(model)
  obs = _batch(model.cfg, 2).observation
  prefix = _prefix(model.cfg, 2)

  @jax.jit
  def kept_and_free(state):
    m = nnx.merge(graphdef, state)
    kept = m.sample_actions(obs, jax.random.key(3), prefix, clean=True)
    return kept, m.sample_actions(obs, jax.random.key(3))

  kept, free = map(np.asarray, kept_and_free(state))
  np.testing.assert_array_equal(kept[:, :D], np.asarray(prefix.actions[:, :D]))
  assert np.abs(free[:, :D] - kept[:, :D]).max() > 0.1  # the sampler would not have chosen it
  assert np.isfinite(kept).all() and np.abs(kept[:, D:] - free[:, D:]).max() > 0  # conditioned


def test_rtc_train_server_serves_prefixes_clean_and_says_so():
  model = _model("flow")
  cfg = model.cfg
  make = lambda rtc: serving_policy.ServingPolicy(
    cfg,
    model,
    serving_policy.identity_norm_stats(cfg),
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
    rtc_max_delay=rtc,
  )
  trained, ordinary = make(6), make(0)
  meta = trained.metadata
  assert (meta["prefix_conditioning"], meta["rtc_max_delay"]) == ("training", 6)
  assert ordinary.metadata["prefix_conditioning"] == "inference"
  pose = np.zeros((cfg.obs_horizon, cfg.proprio_dim), np.float32)
  pose[:, [3, 7]] = 1.0
  obs = {"image": cfg.fake_obs().image[0], "proprio": pose, "instruction": "push"}
  want = np.asarray(_prefix(cfg, 1).actions[0, :8])
  soft = prefix_lib.PrefixRequest(want, "soft", 3)  # 3 surely run: those are kept
  inputs = trained.prepare(obs, soft)
  assert inputs.prefix.mode == "clean" and inputs.prefix.weights.tolist()[:4] == [1, 1, 1, 0]
  assert ordinary.prepare(obs, soft).prefix.mode == "soft"
  actions = trained.infer(inputs, 4)[0]
  np.testing.assert_allclose(actions[:3], want[:3], atol=1e-4, rtol=0)
  assert np.abs(actions[3:8] - want[3:8]).max() > 0.1  # the rest of a soft prefix is not kept
  hard = trained.infer(trained.prepare(obs, prefix_lib.PrefixRequest(want[:D], "hard", D)), 4)[0]
  np.testing.assert_allclose(hard[:D], want[:D], atol=1e-4, rtol=0)


@pytest.mark.parametrize("head", HEADS)
def test_rtc_train_loss_ignores_the_prefix_positions(head):
  """Diffusion on the fine-tuning start (zero-init branch), whose prefix-trained loss is the
  pre-trained policy's bit for bit; flow on the plain policy."""
  model = _model(head, branch=head == "diffusion")
  graphdef, state = nnx.split(model)
  batch = _batch(model.cfg)
  keys_B = keys.per_sample(jax.random.key(2), 4)

  @jax.jit
  def parts(state):
    """The loss, and the denoiser's prediction on the training example it is made of."""
    m = nnx.merge(graphdef, state)
    example = m.denoiser.training_example(batch.actions, batch.action_is_pad, keys_B, SPEC)
    memory, control = m.encode_observation(batch.observation)
    r_drop = keys.split(keys_B, 4)[3]
    cache = m.denoiser.encode_memory(memory, control, rng=keys.fold(r_drop, 0))
    prediction = m.denoiser(example[0], example[1], cache, rng=keys.fold(r_drop, 1))
    losses = [m.compute_loss(batch, keys_B, p) for p in (SPEC, None, NEVER_SPEC)]
    return losses, example, prediction

  (loss, ordinary, empty), (x_t, _, target, positions), prediction = parts(state)
  assert float(loss) != float(ordinary)
  # the prefix machinery drawing no prefix is the ordinary loss bit for bit
  assert np.asarray(empty).tobytes() == np.asarray(ordinary).tobytes()
  given = np.asarray(prefix_training.given(SPEC, keys_B, model.cfg.action_horizon))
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
  if head == "diffusion":  # zero-init invariance: the branch adds exactly nothing
    g0, s0 = nnx.split(_model(head))
    plain = batch.replace(observation=batch.observation.replace(object_masks=None))
    pre = jax.jit(lambda s: nnx.merge(g0, s).compute_loss(plain, keys_B, SPEC))(s0)
    assert np.asarray(pre).tobytes() == np.asarray(loss).tobytes()


def _config(head: str, **train) -> config_lib.ExperimentConfig:
  return config_lib.validate(
    config_lib.ExperimentConfig(
      model=mc.tiny(head=head),
      data=config_lib.DataConfig(batch_size=4),
      train=config_lib.TrainConfig(steps=10, **train),
    )
  )


@functools.cache
def _denoiser_params():
  """The tiny denoiser's initial parameters (the same tree for both heads)."""
  cfg = _config("diffusion")
  create = lambda key: tasks.MemoryDenoiser(cfg.model, key)
  setup = state_lib.build(cfg, "pretrain", sharding.make_mesh(1), create)
  return state_lib.init_params(cfg, setup, create)


def _steps(cfg, steps=2):
  """The train step's lowered text, and the parameters and losses (as bytes) after `steps` of it,
  on the policy's denoiser and head (tasks.MemoryDenoiser) from `_denoiser_params`."""
  create = lambda key: tasks.MemoryDenoiser(cfg.model, key)
  setup = state_lib.build(cfg, "pretrain", sharding.make_mesh(1), create)
  state = state_lib.init_state(setup, jax.tree.map(jnp.copy, _denoiser_params()))
  step = step_lib.jit_train_step(cfg, setup)
  batches = [tasks.memory_batch(cfg.model, 4, 12, seed=i) for i in range(steps)]
  text, losses = step.lower(state, batches[0]).as_text(), []
  for batch in batches:
    state, metrics = step(state, batch)
    losses.append(np.asarray(metrics["loss"]).tobytes())
  return text, [np.asarray(x).tobytes() for x in jax.tree.leaves(state.trainable)], losses


@pytest.mark.parametrize("head", HEADS)
def test_rtc_train_max_delay_0_is_the_ordinary_step_bit_for_bit(head):
  """The project's train step on the policy's denoiser and head, where the prefix lives (the
  whole policy's loss: test_rtc_train_loss_ignores_the_prefix_positions)."""
  ordinary = _config(head, rtc_max_delay=0)
  assert step_lib.rtc_prefix(ordinary) is None  # the ordinary step's code path
  assert step_lib.rtc_prefix(_config(head, **NEVER)) == NEVER_SPEC
  text, params, losses = _steps(ordinary)
  # The prefix machinery, drawing d = 0 for every sample: a step of another program (it draws
  # and masks) that takes none of the head's random draws, so two steps give the same losses
  # and parameters bit for bit.
  text_never, params_never, losses_never = _steps(_config(head, **NEVER))
  assert text_never != text
  assert losses_never == losses and params_never == params


def test_rtc_train_micro_batches_are_weighted_by_their_loss_positions():
  keys_NxM = keys.per_sample(jax.random.key(4), 8).reshape(2, 4)
  pad = np.zeros((2, 4, 16), bool)
  pad[0, :, -3:] = True
  w = np.asarray(step_lib.micro_weights(SPEC, keys_NxM, jnp.asarray(pad)))
  counts = [
    (~np.asarray(prefix_training.given(SPEC, k, 16)) & ~p).sum()
    for k, p in zip(keys_NxM, pad, strict=True)
  ]
  np.testing.assert_allclose(w, np.array(counts) / sum(counts), rtol=1e-6)
  assert counts[0] != counts[1]  # the prefixes and the padding make the shares unequal
  np.testing.assert_allclose(
    step_lib.micro_weights(None, keys_NxM, jnp.asarray(pad)), [13 * 4 / 116, 16 * 4 / 116]
  )


def test_rtc_train_max_delay_must_leave_actions_to_train_on():
  with pytest.raises(config_lib.UserError, match="rtc_max_delay"):
    config_lib.validate(config_lib.ExperimentConfig(train=config_lib.TrainConfig(rtc_max_delay=16)))
  with pytest.raises(config_lib.UserError, match="rtc_delay_distribution"):
    config_lib.TrainConfig(rtc_max_delay=2, rtc_delay_distribution="poisson")
  p = prefix_training.PrefixTraining(4, "exponential", 1.0).probabilities()
  assert p.sum() == pytest.approx(1.0) and (np.diff(p) < 0).all()
  d = np.asarray(prefix_training.delays(SPEC, keys.per_sample(jax.random.key(0), 400)))
  assert set(d.tolist()) == set(range(7))  # uniform over 0..6
