"""The locks shards share a study with: a cell's claim (who runs it now) and a run's training
lock (two processes never train one run at once). Both are flocks, which the system releases
when the process ends, however it ends."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pathlib
import socket

from controlvla_jax.studies.cells import cell_run
from controlvla_jax.studies.study_config import StudyConfig


def claim_path(study: StudyConfig, cell: tuple) -> pathlib.Path:
  return pathlib.Path(study.out_dir) / "claims" / f"{cell_run(study, *cell).name}.lock"


def claim(study: StudyConfig, cell: tuple, shard: int):
  """Yields True while this process holds the cell's flock (out_dir/claims/<run>.lock), False
  when another holds it (`claim_at`)."""
  return claim_at(claim_path(study, cell), shard)


@contextlib.contextmanager
def claim_at(path: pathlib.Path, shard: int):
  """Yields True while this process holds the flock of `path`, False when another holds it. The
  file records the holder (shard, host, pid) for `holder_at`."""
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "a+") as f:
    try:
      fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      yield False
      return
    try:
      f.seek(0)
      f.truncate()
      f.write(json.dumps({"shard": shard, "host": socket.gethostname(), "pid": os.getpid()}))
      f.flush()
      yield True
    finally:
      f.seek(0)
      f.truncate()  # released: nobody holds it


def holder(study: StudyConfig, cell: tuple) -> int | None:
  """The shard that holds `cell` now (`holder_at` its claim file), or None."""
  return holder_at(claim_path(study, cell))


def holder_at(path: pathlib.Path) -> int | None:
  """The shard that holds the claim file `path` now (a holder on another host is taken at its
  word; one on this host must be a live process), or None."""
  try:
    info = json.loads(path.read_text() or "null")
  except (OSError, ValueError):
    return None
  if not isinstance(info, dict):
    return None
  if info.get("host") == socket.gethostname():
    try:
      os.kill(int(info["pid"]), 0)
    except ProcessLookupError:
      return None  # it stopped without a word (killed)
    except PermissionError:
      pass
  return info.get("shard")


@contextlib.contextmanager
def exclusive(run: pathlib.Path):
  """Holds run/.train.lock: two shards never train one run at once; the second waits, then finds
  it finished."""
  run.mkdir(parents=True, exist_ok=True)
  with open(run / ".train.lock", "w") as f:
    try:
      fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      print(f"waiting for another process that trains {run}", flush=True)
      fcntl.flock(f, fcntl.LOCK_EX)
    yield  # closing the file releases the lock
