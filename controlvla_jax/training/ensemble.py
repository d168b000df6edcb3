"""Seeds as a batch dimension: S training seeds of one run trained together, one vmapped step.

Each member is an ordinary run: its own config (the same but for `train.seed`, `data.seed` and
`train.workdir`), parameters, optimizer state, data order and RNG keys, and its own run
directory with the checkpoints, metrics and metadata that `trainer.train` would write, so it is
evaluated, resumed (alone or in an ensemble) and reported exactly as a run trained alone. The
step is `step.train_step` under `jax.vmap` over a leading member axis of the state, the batch
and the seed: the same function of each member's inputs as its own step (the ensemble test
checks it to float tolerance). What is saved: on a GPU one step of S members costs about one
step of one, where a member alone leaves the device mostly idle; on CPU the members share the
fixed per-op costs of each call (BENCHMARKS.md measures both).

  cfg with train.ensemble = S  ->  members(cfg): seeds seed..seed+S-1, runs <workdir>_s<seed>
  train(cfgs, phase, ...)      ->  the S final TrainStates (trainer.train's, one per member)
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax import cache
from controlvla_jax.config import ExperimentConfig
from controlvla_jax.data import stats as stats_lib
from controlvla_jax.data.sharding import global_batch
from controlvla_jax.errors import UserError
from controlvla_jax.training import (
  checkpoints,
  metrics as metrics_lib,
  preflight,
  sharding,
  state as state_lib,
  step as step_lib,
  trainer,
)


def members(cfg: ExperimentConfig) -> list[ExperimentConfig]:
  """The member runs of `cfg.train.ensemble` = S: member i trains seed + i (train and data),
  in `<workdir>_s<seed + i>`, with ensemble 1 (what its run directory records)."""
  t, d = cfg.train, cfg.data
  return [
    dataclasses.replace(
      cfg,
      train=dataclasses.replace(
        t, seed=t.seed + i, ensemble=1, workdir=f"{t.workdir}_s{t.seed + i}"
      ),
      data=dataclasses.replace(d, seed=d.seed + i),
    )
    for i in range(t.ensemble)
  ]


def check_members(cfgs: list[ExperimentConfig]) -> None:
  """Members may differ only in their seeds and run directories (one step serves them all)."""
  if not cfgs:
    raise UserError("an ensemble needs at least one member")

  def common(c):
    return dataclasses.replace(
      c,
      train=dataclasses.replace(c.train, seed=0, workdir="", ensemble=1),
      data=dataclasses.replace(c.data, seed=0),
    )

  base = common(cfgs[0])
  for c in cfgs[1:]:
    if common(c) != base:
      raise UserError(
        "the members of an ensemble differ in more than train.seed, data.seed and train.workdir",
        "train runs of other settings separately",
      )
  dirs = [c.train.workdir for c in cfgs]
  if len(set(dirs)) != len(dirs):
    raise UserError(f"two members of an ensemble share a run directory: {dirs}")


def stack(trees):
  return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def member(tree, i: int):
  return jax.tree.map(lambda x: x[i], tree)


def train(
  cfgs: list[ExperimentConfig],
  phase: str,
  *,
  pretrained: str | None = None,
  batches: list | None = None,
  stats=None,
  progress: bool = True,
):
  """Trains (or resumes) every member run together. Returns their final TrainStates.

  Args:
    cfgs: the members (`members(cfg)`, or the caller's: a study's seeds of one cell).
    phase, pretrained, stats, progress: as trainer.train (stats shared by every member).
    batches: one trainer.BatchFn per member, or None for each config's own data.
  """
  check_members(cfgs)
  if cfgs[0].train.epochs > 0:
    raise UserError(
      "train.epochs sets each run's steps from its data when it starts; an ensemble needs them "
      "fixed and equal",
      "give train.steps (the budget trainer.train would resolve) with train.ensemble",
    )
  cache.use_compilation_cache()
  changed = [preflight.check(c, phase, pretrained, data=batches is None) for c in cfgs]
  embed_fn = None if batches is not None and stats is not None else trainer.text_embedder(cfgs[0])
  stats = stats or trainer.resolve_stats(cfgs[0], phase, pretrained, embed_fn, progress)
  batches = batches or [trainer.pipeline_batches(c, stats, embed_fn) for c in cfgs]
  setup = state_lib.build(cfgs[0], phase, sharding.make_mesh(cfgs[0].train.fsdp))
  workdirs = [pathlib.Path(c.train.workdir) for c in cfgs]
  mngrs = [checkpoints.manager(w, c.train) for w, c in zip(workdirs, cfgs, strict=True)]
  iters = []
  try:
    starts, states, datas = [], [], []
    for c, m, w, ch in zip(cfgs, mngrs, workdirs, changed, strict=True):
      start, state, data = trainer.resume(c, setup, m, w, ch)
      if state is None:
        params = trainer.initial_params(c, phase, setup, pretrained)
        start, state = 0, state_lib.init_state(setup, params)
      checkpoints.check_stats(
        data, stats, "this run's statistics", start, "resume without --stats, or another --workdir"
      )
      starts.append(start)
      states.append(state)
      datas.append(data)
    if len(set(starts)) > 1:
      raise UserError(
        f"the members stand at different steps {starts}: an ensemble steps them together",
        "resume the members one by one (each is an ordinary run), or start new run directories",
      )
    start = starts[0]
    for c, w, b, data in zip(cfgs, workdirs, batches, datas, strict=True):
      checkpoints.write_run_metadata(w, c, phase, stats, pretrained)
      metrics_lib.drop_after(w / "metrics.jsonl", start)
      it = b(start)
      trainer.restore_position(it, data, start)
      iters.append(it)
    trainer.log_param_counts(setup, states[0])
    final = run_loop(cfgs, setup, stack(states), start, iters, mngrs, stats_lib.fingerprint(stats))
  finally:
    for m in mngrs:
      m.wait_until_finished()
      m.close()
    for it in iters:
      trainer.close_batches(it)
  for w in workdirs:
    metrics_lib.plot_loss(w / "metrics.jsonl", w / "loss.png", f"{phase}: {w.name}")
  return [member(final, i) for i in range(len(cfgs))]


def run_loop(cfgs, setup, states, start, iters, mngrs, stats_hash):
  """trainer.run_loop for a stacked state: one vmapped step, each member's records its own."""
  cfg, n = cfgs[0], len(cfgs)
  step_fn = step_lib.jit_ensemble_step(cfg, setup)
  seeds = jnp.asarray([c.train.seed for c in cfgs], jnp.int32)
  writers = [
    metrics_lib.MetricsWriter(
      pathlib.Path(c.train.workdir),
      enabled=jax.process_index() == 0,
      tensorboard=c.train.tensorboard,
    )
    for c in cfgs
  ]
  say = trainer.say if progress_lines(cfg) else (lambda _: None)
  compiled, t0, last = None, _now(), start
  try:
    for step in range(start, cfg.train.steps):
      local = [next(it, None) for it in iters]
      if any(b is None for b in local):
        raise UserError(f"the data ran out at step {step}", "check the dataset and its split")
      batch = stack([global_batch(b, setup.mesh) for b in local])
      if compiled is None:
        compiled = step_fn.lower(states, batch, seeds).compile()
        trainer.barrier(f"controlvla-ensemble-step-compiled-{start}")
      states, m = compiled(states, batch, seeds)
      done = step + 1
      log_now = done % cfg.train.log_every == 0 or done == cfg.train.steps
      save_now = done % cfg.train.checkpoint_every == 0 or done == cfg.train.steps
      if not (log_now or save_now):
        continue
      scalars = {k: np.asarray(v) for k, v in jax.device_get(m).items()}
      rate = (done - last) / max(_now() - t0, 1e-9)
      for i in range(n):
        mine = {k: float(v[i]) for k, v in scalars.items()}
        metrics_lib.check_finite(done, mine)
        if log_now:
          writers[i].write(done, {**mine, "steps_per_s": rate})
      if log_now:
        t0, last = _now(), done
        losses = ", ".join(f"{float(x):.4f}" for x in scalars["loss"])
        say(f"step {done}/{cfg.train.steps}: loss {losses} ({n} members, {rate:.2f} steps/s)")
      if save_now:
        for i in range(n):
          state_i = member(states, i)
          data = trainer.data_item(stats_hash, iters[i])
          policy = state_lib.policy_params(state_i, use_ema=cfg.train.policy_weights == "ema")
          checkpoints.save(mngrs[i], done, state_i, policy, data)
  finally:
    for w in writers:
      w.close()
  return states


def progress_lines(cfg) -> bool:
  return jax.process_index() == 0 and cfg.train.log_every > 0


def _now() -> float:
  import time

  return time.perf_counter()
