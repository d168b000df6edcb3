"""Divergence: a step whose loss, gradient or new weights are not finite never changes the state.

The train step returns a `non_finite` flag (step.py); the guarded step below, one jit around it,
keeps the old weights, optimizer state and EMA where the flag is set (the step counter and the
data still advance) and updates a `Health` record on device: how many steps were skipped and the
first one. Nothing is read back per step: the loop reads `Health` only where it already syncs
(a log line or a checkpoint), so no NaN ever reaches a checkpoint and the check costs no host
round trip. `train.on_non_finite` decides what a bad step means: "stop" (the default) raises at
the next log or save, naming the step, with the newest checkpoint the last finite one; "skip"
trains on and counts it (metrics.jsonl's `skipped_steps`).
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp

from controlvla_jax.training import metrics as metrics_lib, sharding, step as step_lib
from controlvla_jax.training.state import TrainState

POLICIES = ("stop", "skip")


@flax.struct.dataclass
class Health:
  skipped: jax.Array  # int32 [], steps whose update was dropped
  first_bad: jax.Array  # int32 [], the first such step (1-based, as logged), or -1


def healthy() -> Health:
  return Health(jnp.zeros((), jnp.int32), jnp.full((), -1, jnp.int32))


def guarded_step(cfg, setup, state: TrainState, batch, health: Health, seed=None):
  """train_step, with the update dropped where it is not finite. Returns (state, metrics, health).
  `seed` as train_step's: an argument, so one compiled step serves every seed of a config."""
  new, metrics = step_lib.train_step(cfg, setup, state, batch, seed)
  bad = metrics["non_finite"] > 0
  keep = lambda n, o: jax.tree.map(lambda a, b: jnp.where(bad, b, a), n, o)
  new = new.replace(
    trainable=keep(new.trainable, state.trainable),
    opt_state=keep(new.opt_state, state.opt_state),
    ema=keep(new.ema, state.ema),
  )
  first = jnp.where((health.first_bad < 0) & bad, state.step + 1, health.first_bad)
  return new, metrics, Health(health.skipped + bad.astype(jnp.int32), first.astype(jnp.int32))


def jit_guarded_step(cfg, setup):
  """guarded_step jitted with the state's and batch's shardings; state and health are donated.
  Its arguments are (state, batch, health, seed): the seed (int32 []) is no constant of the
  program, so the seeds of one cell share its compile and its persistent-cache entry."""
  rep = sharding.replicated(setup.mesh)
  return jax.jit(
    functools.partial(guarded_step, cfg, setup),
    in_shardings=(setup.state_sharding, sharding.batch_sharding(setup.mesh), rep, rep),
    out_shardings=(setup.state_sharding, rep, rep),
    donate_argnums=(0, 2),
  )


def check(policy: str, health: Health) -> dict[str, int]:
  """Reads `health` (a host sync: call it where the loop syncs anyway) and stops a "stop" run.

  Returns:
    {"skipped_steps": n} for the metrics record.
  Raises:
    metrics.NonFiniteLossError naming the first bad step, under the "stop" policy.
  """
  skipped, first = (int(x) for x in jax.device_get((health.skipped, health.first_bad)))
  if policy == "stop" and first >= 0:
    raise metrics_lib.NonFiniteLossError(
      f"the loss or gradient is not finite at step {first}; the run stops here and its newest "
      "checkpoint (before that step) holds finite weights",
      "lower optim.lr, check the data (`controlvla stats`), set train.on_non_finite=skip, "
      "or resume",
    )
  return {"skipped_steps": skipped}
