"""Every random choice of the input pipeline, as a pure function of where it is made.

A generator is seeded by `SeedSequence([data.seed, purpose, host, *index])`: nothing depends on
how many draws came before, on the thread that makes the draw, or on where a run was resumed.
What each purpose is keyed by (host = process index, source = the dataset's index in the mixture,
(epoch, slot, record) = an episode's location in its host's stream, see rlds.Location):

  SHARDS   (host, source, epoch)                the order of the host's files in an epoch
  POOL     (host, source, epoch, slot, record)  the order of a shuffle pool's windows (keyed by
                                                the location of the pool's first episode)
  EPISODE  (host, source, epoch, slot, record)  per window: which instruction, repeat-frame draws
  MIX      (host, block)                        which dataset each element of the host's stream
                                                comes from (blocks of MIX_BLOCK elements)
  FRAMES   (host, element)                      crop, rotation and colour jitter of one window
"""

from __future__ import annotations

import numpy as np

SHARDS, POOL, EPISODE, MIX, FRAMES = 1, 2, 3, 4, 5
MIX_BLOCK = 4096


def generator(seed: int, purpose: int, *index: int) -> np.random.Generator:
  """A fresh generator for one (seed, purpose, index); the same arguments give the same draws."""
  return np.random.Generator(
    np.random.PCG64(np.random.SeedSequence([int(seed) % 2**63, purpose, *(int(i) for i in index)]))
  )


def mixture_sources(
  seed: int, host: int, weights: np.ndarray, start: int, count: int
) -> np.ndarray:
  """int [count]: the dataset of host elements start .. start + count - 1, drawn by `weights`."""
  p = np.asarray(weights, np.float64) / np.sum(weights)
  out, i = [], start
  while i < start + count:
    block, lo = divmod(i, MIX_BLOCK)
    draws = generator(seed, MIX, host, block).choice(len(p), size=MIX_BLOCK, p=p)
    take = draws[lo : lo + start + count - i]
    out.append(take)
    i += len(take)
  return np.concatenate(out) if out else np.zeros(0, np.int64)
