"""The pure train step and its jit with explicit shardings and donation.

Randomness: the step's key is fold_in(seed, step), and each sample of the global batch draws
from its own key (models/keys.py), so a resumed run repeats the steps an uninterrupted one takes,
and `train.grad_accum` micro-batches give the gradient of the whole batch. `train.rtc_max_delay`
> 0 trains for real-time chunking (models/prefix_training.py); 0 is the ordinary step.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from controlvla_jax import types
from controlvla_jax.config import ExperimentConfig
from controlvla_jax.models import keys, prefix_training
from controlvla_jax.training import optimizer, sharding
from controlvla_jax.training.state import Setup, TrainState


def train_step(
  cfg: ExperimentConfig, setup: Setup, state: TrainState, batch: types.Batch, seed=None
):
  """One optimizer step over the whole batch, in `cfg.train.grad_accum` micro-batches.

  `seed` (an int32 [] array; None: cfg.train.seed) is the training seed, an argument so that an
  ensemble (training/ensemble.py) vmaps one step over its members' seeds.

  Returns:
    (new state, metrics dict of scalars: loss, grad_norm, param_norm, lr, and non_finite: 1.0
    where the loss, the gradient or the new weights are not finite, for training/divergence.py).
  """
  seed = cfg.train.seed if seed is None else seed
  rng = jax.random.fold_in(jax.random.key(seed), state.step)
  loss, grads = loss_and_grads(setup, state, batch, rng, cfg.train.grad_accum, rtc_prefix(cfg))
  updates, opt_state = setup.tx.update(grads, state.opt_state, state.trainable)
  trainable = optax.apply_updates(state.trainable, updates)
  ema = optimizer.ema_update(state.ema, trainable, optimizer.ema_decay(state.step, cfg.optim))
  metrics = {
    "loss": loss,
    "grad_norm": optax.tree.norm(grads),
    "param_norm": optax.tree.norm(trainable),
    "lr": jnp.asarray(setup.lr(state.step), jnp.float32),
  }
  finite = jnp.isfinite(jnp.stack([metrics["loss"], metrics["grad_norm"], metrics["param_norm"]]))
  metrics["non_finite"] = (~finite.all()).astype(jnp.float32)
  new_state = TrainState(state.step + 1, trainable, state.frozen, opt_state, ema)
  return new_state, metrics


def rtc_prefix(cfg: ExperimentConfig) -> prefix_training.PrefixTraining | None:
  """The run's training-time real-time chunking (None with train.rtc_max_delay = 0)."""
  t = cfg.train
  if t.rtc_max_delay == 0:
    return None
  return prefix_training.PrefixTraining(
    t.rtc_max_delay, t.rtc_delay_distribution, t.rtc_delay_scale
  )


def loss_and_grads(
  setup: Setup,
  state: TrainState,
  batch,
  rng: jax.Array,
  accum: int = 1,
  prefix: prefix_training.PrefixTraining | None = None,
):
  """The batch's loss and its gradient w.r.t. the trainable parameters, `accum` micro-batches
  at a time (a scan: one micro-batch's activations live at once).

  Micro-batch i holds samples i, i + accum, i + 2 accum, ... (strided, so each stays split over
  every device of the batch axis), with the same per-sample keys they have in the whole batch.
  The loss is a mean over the actions it reads (non-padded, after the `prefix` drawn for
  training-time RTC), so micro-batch i is weighted by its share of them: the sum is the whole
  batch's loss and gradient, up to float summation order.
  """
  b = _pad_mask(batch).shape[0]
  keys_B = keys.per_sample(rng, b)

  def loss_fn(trainable, batch, keys_B):
    model = nnx.merge(setup.graphdef, trainable, state.frozen)
    return model.compute_loss(batch, keys_B, prefix)

  grad_fn = jax.value_and_grad(loss_fn)
  if accum == 1:
    return grad_fn(state.trainable, batch, keys_B)
  if b % accum:
    raise ValueError(f"a batch of {b} does not split into {accum} micro-batches")
  micro = jax.tree.map(
    lambda x: jnp.swapaxes(x.reshape(b // accum, accum, *x.shape[1:]), 0, 1), (batch, keys_B)
  )
  weights = micro_weights(prefix, micro[1], _pad_mask(micro[0]))

  def add(total, xs):
    (mb, mk), w = xs
    loss, grads = grad_fn(state.trainable, mb, mk)
    return jax.tree.map(lambda t, x: t + w * x, total, (loss, grads)), None

  zeros = (jnp.zeros((), jnp.float32), jax.tree.map(jnp.zeros_like, state.trainable))
  (loss, grads), _ = jax.lax.scan(add, zeros, (micro, weights))
  return loss, grads


def micro_weights(prefix, keys_NxM: jax.Array, is_pad_NxMxA: jax.Array) -> jax.Array:
  """float32 [N]: each of N micro-batches' share of the actions the whole batch's loss reads
  (non-padded, after the `prefix` drawn for each sample; keys [N, M], one per sample)."""
  positions = jax.vmap(lambda k, pad: prefix_training.loss_positions(prefix, k, pad))
  valid = positions(keys_NxM, is_pad_NxMxA).sum(axis=(1, 2)).astype(jnp.float32)
  return valid / jnp.maximum(valid.sum(), 1.0)


def _pad_mask(batch) -> jax.Array:
  """action_is_pad [..., B, T_a] of a types.Batch or of a dict batch (the benchmarks' denoiser)."""
  return batch["action_is_pad"] if isinstance(batch, dict) else batch.action_is_pad


def jit_train_step(cfg: ExperimentConfig, setup: Setup):
  """train_step jitted with the state's and the batch's shardings; the old state is donated."""
  batch_sh = sharding.batch_sharding(setup.mesh)
  return jax.jit(
    functools.partial(train_step, cfg, setup),
    in_shardings=(setup.state_sharding, batch_sh),
    out_shardings=(setup.state_sharding, sharding.replicated(setup.mesh)),
    donate_argnums=(0,),
  )


def jit_ensemble_step(cfg: ExperimentConfig, setup: Setup):
  """train_step vmapped over S members: (states, batches, seeds [S]) -> (states, metrics [S]),
  every leaf with a leading member axis (replicated: each device holds every member's part of
  its shards); the old states are donated."""
  lead = lambda s: jax.sharding.NamedSharding(s.mesh, jax.sharding.PartitionSpec(None, *s.spec))
  state_sh = jax.tree.map(lead, setup.state_sharding)
  replicated = sharding.replicated(setup.mesh)
  step = jax.vmap(functools.partial(train_step, cfg, setup))
  return jax.jit(
    step,
    in_shardings=(state_sh, lead(sharding.batch_sharding(setup.mesh)), replicated),
    out_shardings=(state_sh, replicated),
    donate_argnums=(0,),
  )
