"""What is timed: the project's own train step and sampler, on the denoiser alone or the policy.

The denoiser alone is the reference's setup (Diffusion Policy's transformer with random memory
tokens): `MemoryDenoiser` wraps `Denoiser` with a `compute_loss(batch, rng)`, so the project's
`train_step` (clipping, AdamW, EMA, donation) trains it exactly as it trains the policy.

Names: B batch, A action tokens, M memory tokens without time, D width, E action dim.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.config import ExperimentConfig, TrainConfig
from controlvla_jax.models import denoiser as denoiser_lib, policy as policy_lib
from controlvla_jax.models.config import PolicyConfig
from controlvla_jax.training import sharding, state as state_lib, step as step_lib


class MemoryDenoiser(nnx.Module):
  """The denoiser alone; a batch is {'memory' [B, M, D], 'actions' [B, A, E], 'action_is_pad' [B, A]}."""

  def __init__(self, cfg: PolicyConfig, rng: jax.Array):
    self.denoiser = denoiser_lib.Denoiser(cfg, rngs=nnx.Rngs(params=rng))

  def compute_loss(self, batch: dict, rng: jax.Array, prefix=None) -> jax.Array:
    """`prefix`: training-time RTC's (models/prefix_training.py), as the policy's loss takes it."""
    a, pad, memory = batch["actions"], batch["action_is_pad"], batch["memory"]
    return self.denoiser.loss(a, pad, memory, None, rng, prefix)


def memory_batch(cfg: PolicyConfig, batch: int, memory: int, seed: int = 0) -> dict:
  r = np.random.default_rng(seed)
  pad = np.zeros((batch, cfg.action_horizon), bool)
  pad[:, -2:] = True
  return {
    "memory": r.standard_normal((batch, memory, cfg.denoiser.width)).astype(np.float32),
    "actions": r.uniform(-1, 1, (batch, cfg.action_horizon, cfg.action_dim)).astype(np.float32),
    "action_is_pad": pad,
  }


def experiment(model: PolicyConfig, batch: int) -> ExperimentConfig:
  """The training settings of a pre-training run (AdamW groups, clipping, EMA) at `batch`."""
  cfg = ExperimentConfig(model=model, train=TrainConfig(steps=10_000))
  return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, batch_size=batch))


@dataclasses.dataclass
class TrainTask:
  step_fn: Any  # jitted, donating (state, batch) -> (state, metrics)
  state: Any
  batch: Any
  setup: state_lib.Setup


def train_task(exp: ExperimentConfig, create: state_lib.Create, batch_np) -> TrainTask:
  """The trainer's own setup (`state.build`, pre-training: every parameter trains) of `create`."""
  setup = state_lib.build(exp, "pretrain", sharding.make_mesh(1), create)
  state = state_lib.init_state(setup, state_lib.init_params(exp, setup, create))
  batch = jax.device_put(jax.tree.map(jnp.asarray, batch_np), sharding.batch_sharding(setup.mesh))
  return TrainTask(step_lib.jit_train_step(exp, setup), state, batch, setup)


def denoiser_train_task(cfg: PolicyConfig, batch: int, memory: int) -> TrainTask:
  return train_task(
    experiment(cfg, batch), lambda k: MemoryDenoiser(cfg, k), memory_batch(cfg, batch, memory)
  )


def policy_train_task(cfg: PolicyConfig, batch: int) -> TrainTask:
  return train_task(experiment(cfg, batch), policy_lib.factory(cfg), cfg.fake_batch(batch))


def denoiser_sampler(cfg: PolicyConfig, memory: int, batch: int = 1):
  """The policy's sampler on the denoiser alone, given `memory` random tokens.

  Returns:
    chunk_fn(state, memory, noise): one DDIM chunk (memory K/V, time K/V, every step), jitted;
    step_fn(state, cache, time_kv, x): one denoising step as the chunk runs it, jitted;
    args: (state, memory [B, M, D], noise [B, A, E], cache, time_kv of one step).
  """
  model = denoiser_lib.Denoiser(cfg, rngs=nnx.Rngs(params=jax.random.key(0)))
  # The state is an argument of each function (nnx_utils.pure, not module_jit): the callers
  # run several compiled samplers on one state (bench/ablations.py) and lower them with it.
  graphdef, state = nnx.split(model)
  mem = jnp.asarray(memory_batch(cfg, batch, memory)["memory"])
  noise = jax.random.normal(jax.random.key(1), (batch, cfg.action_horizon, cfg.action_dim))

  def chunk(m, mem, noise):
    return policy_lib.sample_chunk(m, mem, None, noise)

  def step(m, cache, time_kv, x):
    return m(x, jnp.full((batch,), 20), cache, time_kv=time_kv)

  def prepare(m, mem):
    kv = m.time_kv(jnp.array([20]))  # leaves [1, 1, H, K]: one step's
    return m.encode_memory(mem), kv

  jit = lambda fn: jax.jit(nnx_utils.pure(graphdef, fn))
  cache, time_kv = jit(prepare)(state, mem)
  return jit(chunk), jit(step), (state, mem, noise, cache, time_kv)


def policy_sampler(cfg: PolicyConfig, batch: int = 1):
  """-> (jitted sample_actions(state, obs, rng), (state, obs, rng)) of the whole policy."""
  graphdef, state = nnx.split(policy_lib.create(cfg, jax.random.key(0)))
  obs = jax.tree.map(jnp.asarray, cfg.fake_obs(batch))
  fn = jax.jit(nnx_utils.pure(graphdef, policy_lib.ControlVLAPolicy.sample_actions))
  return fn, (state, obs, jax.random.key(2))
