"""The train state, created already sharded on the mesh.

`trainable` and `frozen` partition the policy's parameters by the one trainable filter; the
optimizer state and the EMA exist for `trainable` only.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.config import ExperimentConfig
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.training import optimizer, sharding, trainable as trainable_lib


@flax.struct.dataclass
class TrainState:
  step: jax.Array  # int32 [], optimizer steps taken
  trainable: nnx.State  # parameters that receive gradients
  frozen: nnx.State  # parameters that never change
  opt_state: Any  # optax state, over `trainable` only
  ema: nnx.State  # exponential moving average of `trainable`


@dataclasses.dataclass(frozen=True)
class Setup:
  """Everything static about a run: how the state is split, optimized and placed."""

  graphdef: nnx.GraphDef  # the policy's structure (merge with trainable + frozen)
  tx: optax.GradientTransformation
  lr: optax.Schedule  # the default group's learning rate by step, the one tx uses (logged)
  predicate: Callable[[str], bool]  # the trainable filter on 'a/b/c' paths
  mesh: jax.sharding.Mesh
  state_sharding: Any  # NamedShardings of TrainState
  params_sharding: Any  # NamedShardings of the full parameter state


Create = Callable[[jax.Array], nnx.Module]  # init key -> a module with `compute_loss(batch, rng)`


def build(
  cfg: ExperimentConfig, phase: str, mesh: jax.sharding.Mesh, create: Create | None = None
) -> Setup:
  """Abstract shapes -> sharding rules, without allocating any parameter.

  Args:
    cfg: the optimizer, the trainable filter (`phase`, `finetune.mode`) and the FSDP threshold.
    phase: "pretrain" or "finetune".
    mesh: where the state lives.
    create: the module to train; by default the config's policy (`policy_lib.factory(cfg.model)`). The
      benchmarks pass the denoiser alone.
  """
  pred = trainable_lib.predicate(cfg, phase)
  create = create or policy_lib.factory(cfg.model)
  abstract = nnx_utils.abstract(create)
  graphdef, tr, _ = trainable_lib.split(abstract, pred)
  _, params = nnx.split(abstract, nnx.Param)
  opt = optimizer.make(cfg.optim, cfg.train.steps, tr)
  min_size = cfg.train.fsdp_min_size
  setup = Setup(
    graphdef,
    opt.tx,
    opt.schedules["default"],
    pred,
    mesh,
    None,
    sharding.param_sharding(params, mesh, min_size),
  )
  abstract_state = jax.eval_shape(lambda p: from_params(setup, p), params)
  return dataclasses.replace(
    setup, state_sharding=sharding.param_sharding(abstract_state, mesh, min_size)
  )


def init_params(
  cfg: ExperimentConfig,
  setup: Setup,
  create: Create | None = None,
  only: re.Pattern | None = None,
) -> nnx.State:
  """Fresh parameters (of `create`, as in `build`), each shard created on its device.

  Args:
    only: with a pattern (searched in 'a/b/c' paths), only the matching parameters are created
      and every other leaf is its jax.ShapeDtypeStruct, for a caller that fills them from a
      checkpoint (a fine-tune's pre-trained weights). XLA then compiles only the initializers of
      those leaves (the simulation policy's object branch: 7 CPU s instead of 24); they are
      bitwise the values the full initialization gives them, the same keys reaching them.
  """
  create = create or policy_lib.factory(cfg.model)
  params = lambda key: nnx.state(create(key), nnx.Param)
  key = jax.random.key(cfg.train.seed)
  if only is None:
    return jax.jit(params, out_shardings=setup.params_sharding)(key)
  flat = nnx.to_flat_state(jax.eval_shape(params, key))
  shardings = dict(nnx.to_flat_state(setup.params_sharding))
  picked = [path for path, _ in flat if only.search(nnx_utils.path_str(path))]

  def subset(key):
    full = dict(nnx.to_flat_state(params(key)))
    return [full[path][...] for path in picked]

  out_shardings = [nnx_utils.value(shardings[path]) for path in picked]
  values = dict(zip(picked, jax.jit(subset, out_shardings=out_shardings)(key), strict=True))
  return nnx.from_flat_state(
    [(path, leaf.replace(values[path]) if path in values else leaf) for path, leaf in flat]
  )


def from_params(setup: Setup, params: nnx.State) -> TrainState:
  """Splits full parameters by the trainable filter and starts the optimizer and the EMA."""
  tr, fr = nnx.split_state(params, trainable_lib.nnx_filter(setup.predicate), ...)
  return TrainState(jnp.zeros((), jnp.int32), tr, fr, setup.tx.init(tr), tr)


def init_state(setup: Setup, params: nnx.State) -> TrainState:
  return jax.jit(lambda p: from_params(setup, p), out_shardings=setup.state_sharding)(params)


def abstract_state(cfg: ExperimentConfig, setup: Setup, create: Create | None = None) -> TrainState:
  """The TrainState `init_state` starts from `init_params(cfg, setup, create)`, as
  jax.ShapeDtypeStructs: what restores and compiled-ahead steps are checked against."""
  return jax.eval_shape(lambda: init_state(setup, init_params(cfg, setup, create)))


def policy_params(state: TrainState, use_ema: bool = True) -> nnx.State:
  """The full parameters a served / fine-tuned policy uses: EMA (or raw) trainables + frozen."""
  return nnx.merge_state(state.ema if use_ema else state.trainable, state.frozen)
