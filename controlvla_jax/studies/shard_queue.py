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
  while True:
    done = grid.done()
    left = [c for c in chosen if not cell_done(study, c, done)]
    if deadline is not None:
      need = {c["cell"]: c["seconds_left"] for c in status(study)}
      fits = [c for c in left if need.get(c) is None or time.time() + need[c] <= deadline]
      if left and not fits:
        print(f"shard {k}: none of the {len(left)} cells left fits before the deadline", flush=True)
      left = fits
    if not left:
      return
    for cell in left:
      head = VARIANTS[cell.variant].head
      if VARIANTS[cell.variant].pretrained and pretrain_owner(head, n) != k:
        if not prior_ready(study, head):
          continue  # another shard's pre-training is not there yet
      with claim(study, cell, k) as mine:
        if not mine:
          continue
        # Re-read under the lock: another shard may have finished it since.
        yield cell, grid.done()
        break
    else:
      time.sleep(every_s)  # the cells left are held elsewhere (or wait for a pre-training)
