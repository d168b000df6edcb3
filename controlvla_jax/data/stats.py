"""Normalization statistics over the pipeline's own standardized stream (`controlvla stats`).

Actions are taken exactly as the model is trained on them (every non-padded action of every
window, in cfg.data.action_space) and proprio as the model sees the current frame (the last of
each window's T_o frames, so each decision step counts once). No image is decoded. Mean and std
are exact over any amount of data; the 1st/99th percentiles are exact up to `reservoir` rows and
come from a uniform reservoir sample beyond that (DROID has ~27M steps x 16 actions).
"""

from __future__ import annotations

import numpy as np
from tqdm.auto import tqdm

from controlvla_jax.data import normalize, pipeline


class Accumulator:
  """Streaming per-dimension mean / std (Chan et al.'s merge) and a reservoir for percentiles."""

  def __init__(self, dim: int, reservoir: int = 2_000_000, seed: int = 0):
    self.count, self.mean, self.m2 = 0, np.zeros(dim), np.zeros(dim)
    self.low, self.high = np.full(dim, np.inf), np.full(dim, -np.inf)
    self.cap, self.rng = reservoir, np.random.default_rng(seed)
    self._chunks, self._kept = [np.empty((0, dim))], 0  # filling; one array once full

  @property
  def sample(self) -> np.ndarray:
    """The reservoir: every row so far while fewer than `reservoir`, else a uniform sample."""
    if len(self._chunks) > 1:
      self._chunks = [np.concatenate(self._chunks)]
    return self._chunks[0]

  def add(self, x_NxD: np.ndarray) -> None:
    x = np.asarray(x_NxD, np.float64)
    if not len(x):
      return
    n, mean = len(x), x.mean(0)
    self.low, self.high = np.minimum(self.low, x.min(0)), np.maximum(self.high, x.max(0))
    delta, total = mean - self.mean, self.count + n
    self.m2 += ((x - mean) ** 2).sum(0) + delta**2 * self.count * n / total
    self.mean += delta * n / total
    room = self.cap - self._kept
    if room > 0:
      self._chunks.append(x[:room])
      self._kept += len(x[:room])
    if n > room:  # algorithm R: overall row i (0-based) takes a random slot with prob cap/(i+1)
      rows = x[max(room, 0):]
      first = self.count + max(room, 0)
      slots = self.rng.integers(0, first + np.arange(1, len(rows) + 1))
      keep = slots < self.cap
      self.sample[slots[keep]] = rows[keep]
    self.count = total

  def stats(self) -> normalize.Stats:
    if not self.count:
      raise ValueError("cannot compute statistics of zero samples")
    q01, q99 = np.percentile(self.sample, [1.0, 99.0], axis=0)
    return normalize.Stats(self.mean.copy(), np.sqrt(self.m2 / self.count), q01, q99, self.count,
                           self.low.copy(), self.high.copy())


def compute_stats(cfg, embed_fn=None, *, process_index: int = 0, process_count: int = 1,
                  progress: bool = True) -> normalize.NormStats:
  """NormStats of cfg.data's mixture (one deterministic pass, no augmentation).

  For a quick estimate on part of a dataset, slice its split (DatasetSpec.split="train[:1000]").

  Args:
    cfg: ExperimentConfig; cfg.data.action_space picks the representation.
    embed_fn: accepted so call sites can pass the pipeline's arguments; statistics use no text.
    process_index, process_count: statistics of one host's share (default: all the data).
    progress: show a tqdm bar over episodes.
  """
  del embed_fn
  pipeline.check_config(cfg)
  ds, summaries = pipeline.window_dataset(cfg, train=False, process_index=process_index,
                                          process_count=process_count)
  keep = ("proprio", "actions", "action_is_pad")
  ds = ds.map(lambda w: {k: w[k] for k in keep}).batch(1024)
  dim = cfg.model.action_dim
  acts = Accumulator(dim, seed=cfg.data.seed)
  prop = Accumulator(cfg.model.proprio_dim, seed=cfg.data.seed + 1)
  with tqdm(total=sum(s.expected for s in summaries), unit="episode", disable=not progress,
            desc="norm stats") as bar:
    for x in ds.as_numpy_iterator():
      acts.add(x["actions"][~x["action_is_pad"]])
      prop.add(x["proprio"][:, -1])
      bar.update(min(sum(s.episodes_read for s in summaries), bar.total) - bar.n)
      bar.set_postfix(windows=prop.count, refresh=False)
    bar.update(bar.total - bar.n)  # unreadable episodes never arrive; the pass is complete
  return normalize.NormStats(acts.stats(), prop.stats(), cfg.data.action_space,
                             cfg.data.normalization)
