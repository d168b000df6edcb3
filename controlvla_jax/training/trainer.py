"""Pre-training and fine-tuning loops, made of named helpers.

Both phases are one loop (`train`); they differ in where the parameters start (`initial_params`),
which of them train (the trainable filter) and where the norm statistics come from.
"""

from __future__ import annotations

import logging
import pathlib
import time
from collections.abc import Callable, Iterator

import jax
import numpy as np
import orbax.checkpoint as ocp
from tqdm import tqdm

from controlvla_jax import cache, nnx_utils, types
from controlvla_jax.config import ExperimentConfig
from controlvla_jax.data import budget, stats as stats_lib
from controlvla_jax.data.normalize import NormStats
from controlvla_jax.data.sharding import global_batch
from controlvla_jax.errors import UserError
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.training import (
  checkpoints,
  divergence,
  merge,
  metrics as metrics_lib,
  peers,
  preemption,
  preflight,
  sharding,
  state as state_lib,
  trainable,
)

log = logging.getLogger(__name__)
# start step -> per-host NumPy batches. An iterator that also has position() and restore()
# (data/batches.Batches) is put where the checkpoint left it instead, never replayed.
BatchFn = Callable[[int], Iterator[types.Batch]]


def text_embedder(cfg: ExperimentConfig):
  from controlvla_jax.text.embedder import TextEmbedder

  return TextEmbedder(kind=cfg.data.text_encoder, cache_dir=cfg.data.text_cache_dir)


def resolve_stats(
  cfg: ExperimentConfig, phase: str, pretrained: str | None, embed_fn, progress: bool = True
) -> NormStats:
  """The run's norm statistics: a given file, the pre-trained run's, or computed once now."""
  if cfg.data.stats_path:
    return NormStats.load(cfg.data.stats_path)
  if phase == "finetune" and pretrained and cfg.finetune.reuse_norm_stats:
    return NormStats.load(pathlib.Path(pretrained) / "norm_stats.json")
  existing = pathlib.Path(cfg.train.workdir) / "norm_stats.json"
  if existing.exists():  # a resumed run keeps the statistics it started with
    return NormStats.load(existing)
  return stats_lib.compute_stats(cfg, embed_fn, progress=progress)


def pipeline_batches(cfg: ExperimentConfig, stats: NormStats, embed_fn) -> BatchFn:
  """The RLDS pipeline; on resume `restore_position` continues it from the checkpoint.
  With data.in_memory, the few-shot set held in memory instead (data/memory.py: every batch a
  function of its step, so it starts at `start`)."""
  if cfg.data.in_memory:
    from controlvla_jax.data import memory

    return memory.batches(cfg, stats, embed_fn)
  from controlvla_jax.data import pipeline

  def batches(start: int):
    del start  # a resumed stream is positioned by restore(), in O(1)
    return pipeline.make_dataset(
      cfg,
      stats,
      embed_fn,
      train=True,
      process_index=jax.process_index(),
      process_count=jax.process_count(),
    )

  return batches


def resumable(batch_iter) -> bool:
  return hasattr(batch_iter, "position") and hasattr(batch_iter, "restore")


def restore_position(batch_iter, data: dict | None, start: int) -> None:
  """Puts a resumed run's data stream where the checkpoint at `start` left this process's."""
  if not start or not resumable(batch_iter):
    return
  saved = (data or {}).get("pipeline")
  if saved is None:
    say(
      f"the checkpoint at step {start} holds no input-pipeline position (an older version, or "
      "batches given by the caller): the data stream starts from its beginning"
    )
    return
  hosts, me = saved["hosts"], jax.process_index()
  batch_iter.restore(hosts[me] if me < len(hosts) else hosts[0])  # a count change is refused


def close_batches(batch_iter) -> None:
  """Stops a batch source's threads (the pipeline's prefetch and frame workers), if it has any."""
  close = getattr(batch_iter, "close", None)
  if close is not None:
    close()


def data_item(stats_hash: str, batch_iter) -> dict:
  """A checkpoint's `data` item: the statistics' hash and every process's data position.

  Every process calls it at the same step (the positions are gathered).
  """
  pipeline = None
  if resumable(batch_iter):
    hosts = checkpoints.gather_json(batch_iter.position())
    pipeline = {"process_count": len(hosts), "hosts": hosts}
  return {"stats_hash": stats_hash, "pipeline": pipeline}


def initial_params(cfg: ExperimentConfig, phase: str, setup, pretrained: str | None):
  """Fresh params; in fine-tuning, the pre-trained ones merged in (object branch from init)."""
  if phase != "finetune" or not cfg.finetune.use_pretrained:
    return with_vision_weights(cfg, state_lib.init_params(cfg, setup))
  # Only the object branch comes from init: the rest is shapes that the checkpoint fills.
  params = state_lib.init_params(cfg, setup, only=policy_lib.OBJECT_BRANCH_PATTERN)
  pre_cfg, _ = checkpoints.read_run_config(pretrained)  # preflight checked that it fits
  pre_model = pre_cfg.model.replace(object_branch=False)
  from flax import nnx

  abstract = nnx.state(nnx_utils.abstract(policy_lib.factory(pre_model)), nnx.Param)
  shardings = sharding.param_sharding(abstract, setup.mesh, cfg.train.fsdp_min_size)
  mngr = checkpoints.manager(pathlib.Path(pretrained))
  try:
    step, pre = checkpoints.restore(
      mngr, {"policy": checkpoints.abstract_with_sharding(abstract, shardings)}
    )
  finally:
    mngr.close()
  if step is None:
    raise UserError(f"--pretrained {pretrained} holds no checkpoint")
  merged, from_init = merge.merge_pretrained(
    params, pre["policy"], policy_lib.OBJECT_BRANCH_PATTERN
  )
  log.info(
    "loaded pre-trained step %d from %s; %d tensors from init (object branch)",
    step,
    pretrained,
    len(from_init),
  )
  return merged


def with_vision_weights(cfg: ExperimentConfig, params):
  """Puts the converted CLIP weights (cfg.model.vision.weights) into fresh params, in place of
  the vision encoder's init, each tensor on the sharding its init had."""
  if not cfg.model.vision.weights:
    return params
  from flax import nnx

  from controlvla_jax.weights import clip_vision as weights

  loaded = {
    trainable.path_str(p): v
    for p, v in nnx.to_flat_state(
      weights.load_vision_weights(cfg.model.vision.weights, cfg.model.vision)
    )
  }
  out = []
  for path, leaf in nnx.to_flat_state(params):
    key = trainable.path_str(path)
    if key.startswith("vision/"):
      value = loaded.pop(key[len("vision/") :])[...]
      leaf = leaf.replace(jax.device_put(value, leaf[...].sharding))
    out.append((path, leaf))
  if loaded:
    raise ValueError(f"vision weights have tensors the encoder lacks: {sorted(loaded)}")
  log.info("vision encoder initialized from %s", cfg.model.vision.weights)
  return nnx.from_flat_state(out)


def log_param_counts(setup, state) -> None:
  count = lambda tree: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))
  print(
    f"trainable {count(state.trainable):,d} params, frozen {count(state.frozen):,d}, "
    f"optimizer state {count(state.opt_state):,d} values; mesh {dict(setup.mesh.shape)}"
  )


def say(message: str) -> None:
  """A status line for the person running this (process 0 only)."""
  if jax.process_index() == 0:
    print(message, flush=True)


def train(
  cfg: ExperimentConfig,
  phase: str,
  *,
  pretrained: str | None = None,
  batches: BatchFn | None = None,
  stats: NormStats | None = None,
  progress: bool = True,
  checked: list[str] | None = None,
):
  """Runs (or resumes) a run in cfg.train.workdir. Returns the final TrainState.

  The fast checks (preflight; `checked` is their result where the caller ran them) come first,
  then the statistics, then the state; the run directory is written only once the config has
  been accepted against what it holds.
  """
  cache.use_compilation_cache()
  if batches is None and cfg.train.epochs > 0:  # train.steps from the data's windows
    preflight.check_datasets(cfg)
    cfg, plan = budget.resolve(cfg)
    say(f"budget: {plan.describe()}")
  changed = (
    checked
    if checked is not None
    else preflight.check(cfg, phase, pretrained, data=batches is None)
  )
  workdir = pathlib.Path(cfg.train.workdir)
  embed_fn = None if batches is not None and stats is not None else text_embedder(cfg)
  stats = stats or resolve_stats(cfg, phase, pretrained, embed_fn, progress)
  batches = batches or pipeline_batches(cfg, stats, embed_fn)
  setup = state_lib.build(cfg, phase, sharding.make_mesh(cfg.train.fsdp))
  had = [p for p in (workdir / "checkpoints", workdir) if p.exists()]
  mngr, batch_iter, stopped = checkpoints.manager(workdir, cfg.train), None, None
  write_errors = checkpoints.WriteErrors(mngr)
  try:  # also on interruption: the checkpoints already started are completed
    start, state, data = resume(cfg, setup, mngr, workdir, changed)
    if state is None:
      start, state = 0, state_lib.init_state(setup, initial_params(cfg, phase, setup, pretrained))
    checkpoints.check_stats(
      data,
      stats,
      "this run's statistics",
      start,
      "resume without --stats / data.stats_path, or give another --workdir",
    )
    checkpoints.write_run_metadata(workdir, cfg, phase, stats, pretrained)
    metrics_lib.drop_after(workdir / "metrics.jsonl", start)
    log_param_counts(setup, state)
    batch_iter = batches(start)
    restore_position(batch_iter, data, start)
    stats_hash, title = stats_lib.fingerprint(stats), f"{phase}: {workdir.name}"
    with preemption.Guard() as guard, write_errors:
      state = run_loop(
        cfg, setup, state, start, batch_iter, mngr, workdir, progress, stats_hash, guard, title
      )
  except preemption.Preempted as e:
    stopped = e
  finally:
    with write_errors:
      mngr.wait_until_finished()
    mngr.close()
    close_batches(batch_iter)
    for p in (workdir / "checkpoints", workdir):  # a run refused before it wrote anything
      checkpoints.drop_if_empty(p, p in had)
  if stopped is not None:  # the preemption checkpoint is complete now
    say(stopped.message)
    raise stopped
  return state  # loss.png was refreshed with the last checkpoint (run_loop)


def resume(cfg: ExperimentConfig, setup, mngr, workdir: pathlib.Path, changed: list[str]):
  """(step, TrainState, data item) of the newest checkpoint that restores, or (0, None, None)
  for a new run (the data item: checkpoints.py; None in checkpoints written before it).

  Both items of a step must restore; a damaged step is moved to broken_checkpoints/ (kept) and
  the one before it is used, so the run can write that step again.
  """
  abstract = checkpoints.abstract_with_sharding(
    state_lib.abstract_state(cfg, setup), setup.state_sharding
  )
  policy = checkpoints.abstract_with_sharding(
    jax.eval_shape(state_lib.policy_params, abstract), state_lib.policy_params(setup.state_sharding)
  )
  had = mngr.all_steps()
  try:
    step, restored = checkpoints.restore(
      mngr, {"state": abstract, "policy": policy}, set_aside=workdir / checkpoints.BROKEN_DIR
    )
  except checkpoints.CheckpointMismatchError as e:
    if not changed:
      raise
    raise UserError(
      e.message,
      f"this resume changes {'; '.join(changed)}: resume without "
      "those overrides, or give another --workdir",
    ) from None
  if restored is None:
    if had:
      say(
        f"no checkpoint of {workdir} restores (kept in {checkpoints.BROKEN_DIR}/): "
        "starting at step 0"
      )
    return 0, None, None
  say(f"resumed from step {step}" + (f"; changed: {', '.join(changed)}" if changed else ""))
  return step, restored["state"], checkpoints.restore_data(mngr, step)


def barrier(name: str, timeout_s: float = 1800.0) -> None:
  """Every process waits here for the others (the coordination service's barrier, not a
  collective: it needs no compiled program, and it waits as long as `timeout_s`). `name` must
  be the same on every process and new to the run."""
  if jax.process_count() == 1:
    return
  # orbax's public handle on the coordination service's barrier (jax.distributed.initialize's
  # client), a no-op with one process.
  ocp.multihost.get_barrier_sync_fn()(key=name, timeout_ms=int(timeout_s * 1000))


def run_loop(
  cfg,
  setup,
  state,
  start,
  batch_iter,
  mngr,
  workdir,
  progress,
  stats_hash=None,
  guard=None,
  plot_title="",
):
  """Steps from `start` to cfg.train.steps; a `guard` (preemption.Guard) that fires stops it
  after a checkpoint of the step it is at (preemption.Preempted). loss.png (titled `plot_title`)
  is redrawn at every checkpoint, so a long run's curve can be read while it trains."""
  step_fn = divergence.jit_guarded_step(cfg, setup)
  health = jax.device_put(divergence.healthy(), sharding.replicated(setup.mesh))
  seed = jax.device_put(np.int32(cfg.train.seed), sharding.replicated(setup.mesh))
  writer = metrics_lib.MetricsWriter(
    workdir, enabled=jax.process_index() == 0, tensorboard=cfg.train.tensorboard
  )
  bar = tqdm(
    range(start, cfg.train.steps),
    initial=start,
    total=cfg.train.steps,
    disable=not progress or jax.process_index() != 0,
    dynamic_ncols=True,
  )
  t0, last = time.perf_counter(), start
  compiled, watch = None, peers.Watch(cfg.train.peer_timeout_s)
  try:
    for step in bar:
      local = next(batch_iter, None)
      if local is None:
        raise UserError(
          f"the data ran out at step {step}", "check the dataset and its split (data.datasets)"
        )
      batch = global_batch(local, setup.mesh)
      if compiled is None:
        # Compiled ahead, then every process waits for the others: the first step's
        # collectives start together, however long each host's compile took (CPU collectives
        # give up on a peer after 30 s).
        compiled = step_fn.lower(state, batch, health, seed).compile()
        barrier(f"controlvla-train-step-compiled-{start}")
        watch.start(str(start))  # several processes: a lost one ends this one in one line
      state, m, health = compiled(state, batch, health, seed)
      done = step + 1
      stop = guard is not None and guard.stop_at(done)
      log_now = done % cfg.train.log_every == 0 or done == cfg.train.steps
      save_now = done % cfg.train.checkpoint_every == 0 or done == cfg.train.steps or stop
      if log_now or save_now:  # the only host syncs: a bad step is caught before any save
        scalars = {k: float(v) for k, v in jax.device_get(m).items()}
        scalars.update(divergence.check(cfg.train.on_non_finite, health))
      if log_now:
        rate = (done - last) / max(time.perf_counter() - t0, 1e-9)
        t0, last = time.perf_counter(), done
        writer.write(done, {**scalars, "steps_per_s": rate})
        bar.set_postfix(loss=f"{scalars['loss']:.4f}", it_s=f"{rate:.2f}")
        if not progress:
          say(metrics_lib.loss_line(done, cfg.train.steps, scalars, rate))
      if save_now:
        policy = state_lib.policy_params(state, use_ema=cfg.train.policy_weights == "ema")
        checkpoints.save(mngr, done, state, policy, data_item(stats_hash, batch_iter))
        if jax.process_index() == 0:
          metrics_lib.plot_loss(workdir / "metrics.jsonl", workdir / "loss.png", plot_title)
      if stop:
        raise preemption.Preempted(guard.describe(done, mngr.directory))
  except Exception as e:
    watch.settle(e)  # a collective that lost its peer: the watch's one line, not this
    raise
  finally:
    watch.stop()
    writer.close()
    bar.close()
  return state
