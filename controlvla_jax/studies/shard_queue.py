"""The queue the shards of a study share: each takes the first cell in `cells` order that is
neither done nor held by another (`claims.claim`), so the shards finish together and seeds finish
in order; a shard that stops releases its cell to the others."""

from __future__ import annotations

import time

from controlvla_jax.studies.cells import cell_done, select
from controlvla_jax.studies.claims import claim
from controlvla_jax.studies.runs import prior_ready
from controlvla_jax.studies.status import status
from controlvla_jax.studies.study_config import StudyConfig
from controlvla_jax.studies.trials import trials
from controlvla_jax.studies.variants import VARIANTS


def pretrain_owner(head: str, n: int) -> int:
  """The shard that pre-trains `head` of n shards: shard 0 the diffusion head, shard 1 % n any
  other; the rest wait for it (`claims.exclusive` guards a run against a second trainer anyway)."""
  return 0 if head == "diffusion" else 1 % n


def queue(
  study: StudyConfig,
  shard: tuple[int, int] = (0, 1),
  every_s: float = 60.0,
  deadline: float | None = None,
  only: tuple[str, ...] = (),
):
  """(cell, the evaluations done) for each cell this shard takes, until every cell is done (or,
  with a `deadline`, a time.time(), until no cell left fits before it; with `only`, glob
  patterns, every cell that `select` keeps).

  A cell is taken by holding `claim`'s lock while the caller runs it (until the next item is
  asked for): the first cell in `cells` order that is not done, that no other process holds, and
  whose pre-training is there or is this shard's to do (`pretrain_owner`). While every cell left
  is held elsewhere, it waits: a cell whose holder stops is taken over (it resumes from its
  checkpoint), so no cell is left behind. A deadline skips the cells whose estimated time left
  (`status`) does not fit before it: a process with a wall-clock limit, whose disk does not
  outlive it, starts only cells it can finish. A cell without an estimate yet always fits."""
  k, n = shard
  chosen = select(study, only)
  grid = trials(study)

  def left():
    done = grid.done()
    return [c for c in chosen if not cell_done(study, c, done)]

  def ready(cell) -> bool:
    head = VARIANTS[cell.variant].head
    if VARIANTS[cell.variant].pretrained and pretrain_owner(head, n) != k:
      return prior_ready(study, head)  # another shard's pre-training may not be there yet
    return True

  def need():
    return {c["cell"]: c["seconds_left"] for c in status(study)}

  claim_fn = lambda cell: claim(study, cell, k)
  for cell in take(left, ready, claim_fn, need, deadline, every_s, f"shard {k}"):
    # Re-read under the lock: another shard may have finished it since.
    yield cell, grid.done()


def take(left, ready, claim_fn, need=None, deadline=None, every_s: float = 60.0, who: str = ""):
  """The cells a shard takes, one at a time, each while it holds `claim_fn(cell)` (a context
  manager that gives whether it holds it): the first of `left()` (the cells not done, in order,
  read again before each) that is `ready(cell)` and that no other process holds; while every
  cell left is held elsewhere or not ready, it waits `every_s`. With a `deadline`, only cells
  whose `need()[cell]` (seconds; None: not measured yet) fits before it. Ends when no cell is
  left (or none left fits)."""
  while True:
    todo = left()
    if deadline is not None:
      needs = need()
      fits = [c for c in todo if needs.get(c) is None or time.time() + needs[c] <= deadline]
      if todo and not fits:
        print(f"{who}: none of the {len(todo)} cells left fits before the deadline", flush=True)
      todo = fits
    if not todo:
      return
    for cell in todo:
      if not ready(cell):
        continue
      with claim_fn(cell) as mine:
        if not mine:
          continue
        yield cell
        break
    else:
      time.sleep(every_s)  # the cells left are held elsewhere (or wait for a prerequisite)
