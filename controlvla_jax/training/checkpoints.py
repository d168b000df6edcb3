"""orbax checkpoints of a run: the train state (for resuming) and the policy's parameters (for
serving and fine-tuning: the EMA or the raw weights, train.policy_weights). The JSON files
beside them are in `rundir.py`.

Layout: <run>/checkpoints/<step>/{state,policy,data}/ (orbax items). `data` is JSON:
{"stats_hash": the fingerprint of the norm statistics the step was trained with (data/stats.py),
"pipeline": {"process_count": P, "hosts": [each process's input-pipeline position]} or null where
the batches came from the caller}; the server refuses a norm_stats.json whose hash differs, and a
resume continues every host's data stream where it stood. Every restore is onto an abstract
target and checked against it first: a missing, extra or mis-shaped tensor is a
`CheckpointMismatchError` naming them (the config differs: no fallback). Any other failure is a
damaged step: the next older one is tried, and in training the damaged step is moved to
<run>/broken_checkpoints/<step>/ (kept for inspection, with the error in <step>.error.txt) so the
run can write that step again. A step half-written when a process was killed never counts: orbax
writes into <step>.orbax-checkpoint-tmp-<time>/ and renames only a finished step. A save that fails
(a full disk: any OSError) leaves checkpoints/ as it was before it (`WriteErrors`: the unfinished
folder is removed), and a directory in which no step restores is one line naming it and the first
error (`NoCheckpointError`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import pathlib
import shutil
import time

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.data.normalize import NormStats
from controlvla_jax.errors import UserError
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.training import rundir

log = logging.getLogger(__name__)
read_run_config, write_run_metadata = rundir.read_config, rundir.write_metadata  # kept names
BROKEN_DIR = "broken_checkpoints"


class CheckpointMismatchError(UserError):
  """A checkpoint whose tensors are not the ones the config builds (not a damaged file)."""


class NoCheckpointError(UserError):
  """Every step of a checkpoint directory failed to restore (serving, a pre-trained run)."""


TMP_GLOB = "*.orbax-checkpoint-tmp*"


class WriteErrors:
  """A context (reusable: enter it around each save and each wait) that turns an OSError of a save
  (raised by the save or by a later wait) into one UserError, after removing the unfinished step
  folders that appeared since this object was made, so checkpoints/ is as it was before."""

  def __init__(self, mngr: ocp.CheckpointManager):
    self.mngr, self.root = mngr, pathlib.Path(mngr.directory)
    self.before = set(self.root.glob(TMP_GLOB))

  def __enter__(self) -> WriteErrors:
    return self

  def __exit__(self, kind, e, tb) -> None:
    err = _os_error(e) if e is not None else None
    if err is None:
      return
    if jax.process_index() == 0:
      # The failed write is one of the save's threads; the others (the arrays' writes) may still
      # be filling the unfinished folder: let them end before it is removed, and remove again
      # whatever a late one wrote after that.
      with contextlib.suppress(Exception):
        self.mngr.wait_until_finished()
      deadline = time.monotonic() + 10.0
      while (left := set(self.root.glob(TMP_GLOB)) - self.before) and time.monotonic() < deadline:
        for p in left:
          shutil.rmtree(p, ignore_errors=True)
        time.sleep(0.1)
    raise UserError(
      f"could not write a checkpoint in {self.root}: {err.strerror or err} (errno {err.errno}); "
      f"it is as it was before that save (newest step: {self.mngr.latest_step()})",
      "free disk space (or fix the file system), then rerun the same command to resume",
    ) from None


def _os_error(e: BaseException) -> OSError | None:
  """The OSError that `e` is or was raised from (orbax re-raises its threads' errors)."""
  seen = set()
  while e is not None and id(e) not in seen:
    if isinstance(e, OSError):
      return e
    seen.add(id(e))
    e = e.__cause__ or e.__context__
  return None


def drop_if_empty(directory: pathlib.Path, existed: bool) -> None:
  """Removes `directory` if this run created it and left nothing in it (a run refused early)."""
  if not existed and jax.process_index() == 0 and directory.is_dir():
    with contextlib.suppress(OSError):
      directory.rmdir()  # only if empty


def manager(workdir: pathlib.Path, cfg=None) -> ocp.CheckpointManager:
  """The run's CheckpointManager; `cfg` (a TrainConfig) sets which steps are kept: the newest
  `keep_checkpoints`, and every multiple of `keep_period` (a curve to evaluate later)."""
  options = ocp.CheckpointManagerOptions(
    max_to_keep=cfg.keep_checkpoints if cfg else None,
    keep_period=(cfg.keep_period or None) if cfg else None,
    enable_async_checkpointing=True,
    create=True,
  )
  handlers = {name: ocp.StandardCheckpointHandler() for name in ("state", "policy")}
  handlers["data"] = ocp.JsonCheckpointHandler()
  return ocp.CheckpointManager(
    pathlib.Path(workdir).resolve() / "checkpoints", options=options, item_handlers=handlers
  )


def save(
  mngr: ocp.CheckpointManager, step: int, state, policy_params: nnx.State, data: dict | None = None
) -> None:
  """Asynchronous save; `mngr.wait_until_finished()` before the process exits.

  Args:
    data: the `data` item (JSON; the same on every process, see `gather_json`).
  """
  items = {"state": ocp.args.StandardSave(state), "policy": ocp.args.StandardSave(policy_params)}
  if data is not None:
    items["data"] = ocp.args.JsonSave(data)
  mngr.save(step, args=ocp.args.Composite(**items), force=True)


def restore_data(mngr: ocp.CheckpointManager, step: int) -> dict | None:
  """The `data` item of a step, or None where the step has none (written before it existed)."""
  if not (pathlib.Path(mngr.directory) / str(step) / "data").exists():
    return None
  return mngr.restore(step, args=ocp.args.Composite(data=ocp.args.JsonRestore()))["data"]


def gather_json(obj) -> list:
  """Every process's `obj` (JSON-able), in process order; one process: [obj]."""
  if jax.process_count() == 1:
    return [obj]
  from jax.experimental import multihost_utils

  raw = np.frombuffer(json.dumps(obj).encode(), np.uint8)
  lengths = np.asarray(multihost_utils.process_allgather(np.array([len(raw)], np.int32))).reshape(
    -1
  )
  padded = np.zeros(int(lengths.max()), np.uint8)
  padded[: len(raw)] = raw
  rows = np.asarray(multihost_utils.process_allgather(padded))
  return [json.loads(bytes(row[:n])) for row, n in zip(rows, lengths, strict=True)]


def check_against(abstract, metadata, where: str = "checkpoint") -> None:
  """Raises one CheckpointMismatchError naming every leaf whose path or shape differs."""
  want, have = _shapes_by_path(abstract), _shapes_by_path(metadata)
  problems = [f"missing {k}" for k in want if k not in have]
  problems += [f"extra {k}" for k in have if k not in want]
  problems += [
    f"mis-shaped {k} (expected {want[k]}, has {have[k]})"
    for k in want
    if k in have and want[k] != have[k]
  ]
  if problems:
    more = f" and {len(problems) - 6} more" if len(problems) > 6 else ""
    raise CheckpointMismatchError(
      f"{where} does not match the expected state: {'; '.join(problems[:6])}{more}",
      "it was written with another model config or code version",
    )


def _shapes_by_path(tree) -> dict[str, tuple]:
  """'a/b/0/c' -> shape; the same string whether a level is an attribute, a key or an index."""
  name = lambda k: str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k))))
  return {
    "/".join(name(k) for k in path): tuple(x.shape)
    for path, x in jax.tree_util.tree_leaves_with_path(tree)
  }


def restore(
  mngr: ocp.CheckpointManager,
  items: dict,
  step: int | None = None,
  set_aside: pathlib.Path | None = None,
):
  """Restores the `items` ({name: abstract tree}) of `step`, or of the newest step that restores.

  Args:
    set_aside: where a damaged step is moved (training); None leaves the files alone (serving,
      reading a pre-trained run).
  Returns:
    (step, {name: restored tree}), or (None, None) when no step restores (or none exists).
  """
  steps = sorted(mngr.all_steps(), reverse=True) if step is None else [step]
  first = None
  for i, s in enumerate(steps):
    try:
      return s, _restore_step(mngr, s, items)
    except CheckpointMismatchError:
      raise
    except Exception as e:  # noqa: BLE001 - any damaged-file error: try the previous step
      reason = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
      first = first or f"step {s}: {reason}"
      if set_aside is None and i + 1 == len(steps):
        raise NoCheckpointError(
          f"no checkpoint in {mngr.directory} restores ({len(steps)} tried; newest {first})",
          "give a run directory whose checkpoints are complete, or train it again",
        ) from None
      moved = _set_aside(mngr, s, set_aside, reason) if set_aside is not None else None
      then = f"trying step {steps[i + 1]}" if i + 1 < len(steps) else "no older step left"
      log.warning(
        "checkpoint at step %d failed to restore (%s)%s; %s",
        s,
        reason,
        f", moved to {moved}" if moved else "",
        then,
      )
  return None, None


def _restore_step(mngr: ocp.CheckpointManager, step: int, items: dict) -> dict:
  metadata = mngr.item_metadata(step)
  for name, abstract in items.items():
    if metadata.get(name) is None:
      raise FileNotFoundError(f"step {step} has no readable {name!r} item")
    check_against(abstract, metadata[name], f"checkpoint {name!r} at step {step}")
  restored = mngr.restore(
    step,
    args=ocp.args.Composite(
      **{name: ocp.args.StandardRestore(abstract) for name, abstract in items.items()}
    ),
  )
  return {name: restored[name] for name in items}


def _set_aside(
  mngr: ocp.CheckpointManager, step: int, dest_root: pathlib.Path, reason: str
) -> pathlib.Path:
  """Moves a damaged step out of orbax's sight (process 0; the others wait) and reloads."""
  src = pathlib.Path(mngr.directory) / str(step)
  dest, n = dest_root / str(step), 1
  while dest.exists() or dest.with_name(dest.name + ".error.txt").exists():
    n += 1
    dest = dest_root / f"{step}-{n}"
  if jax.process_index() == 0:
    dest_root.mkdir(parents=True, exist_ok=True)
    shutil.move(str(src), str(dest))
    dest.with_name(dest.name + ".error.txt").write_text(reason + "\n")
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices(f"set aside checkpoint {step}")
  mngr.reload()
  return dest


def abstract_with_sharding(tree, shardings):
  return jax.tree.map(
    lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings
  )


def load_policy(workdir: str | pathlib.Path, step: int | None = None):
  """The newest (or given) policy of a run, on the first local device, ready to serve.

  Returns:
    (PolicyConfig, ControlVLAPolicy module, NormStats, step).
  """
  workdir = pathlib.Path(workdir)
  cfg, _ = read_run_config(workdir)
  stats = NormStats.load(workdir / "norm_stats.json")
  graphdef, abstract = nnx.split(nnx_utils.abstract(policy_lib.factory(cfg.model)))
  device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  abstract = jax.tree.map(
    lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), abstract
  )
  mngr = manager(workdir)
  try:
    got, restored = restore(mngr, {"policy": abstract}, step)
    data = restore_data(mngr, got) if got is not None else None
  finally:
    mngr.close()
  if got is None:
    raise UserError(
      f"{workdir} holds no checkpoint yet",
      "train it first, or wait for its first checkpoint (train.checkpoint_every)",
    )
  check_stats(
    data,
    stats,
    f"the norm statistics in {workdir / 'norm_stats.json'}",
    got,
    "put back the run's own norm_stats.json, or serve the run they belong to",
  )
  return cfg.model, nnx.merge(graphdef, restored["policy"]), stats, got


def check_stats(data: dict | None, stats: NormStats, what: str, step: int, hint: str) -> None:
  """Refuses statistics whose hash differs from the one checkpoint `step` was trained with
  (`data` is its data item; nothing to check where it has none)."""
  from controlvla_jax.data.stats import fingerprint

  want, have = (data or {}).get("stats_hash"), fingerprint(stats)
  if want is not None and want != have:
    raise UserError(
      f"{what} (hash {have}) are not the ones the checkpoint at step {step} was "
      f"trained with (hash {want}): proprio and actions would be scaled wrongly",
      hint,
    )
