"""Normalization statistics of a dataset mixture (`controlvla stats`), from its low-dim features.

Actions are taken exactly as the model is trained on them (every non-padded action of every
window, in cfg.data.action_space, after the same episode checks and idle trimming) and proprio
pooled over all T_o frames of every window, as the released normalizer pools B x T_o (the
current frame alone would give the relative proprio a zero range: its current pose is the
identity by construction, and the history frames' offsets would pass through unscaled). Only
poses, grippers, actions and metadata are parsed: no camera feature is read from a record, let
alone decoded. Files are read in parallel (`workers` of TensorFlow's threads over up to WAVE open
files), and each file's rows are merged in file order, so the result depends neither on the
thread schedule nor on the number of workers. Mean and std are exact over any amount of data;
the 1st/99th percentiles are exact up to `reservoir` rows and come from a uniform sample beyond
that (DROID has ~27M steps x 16 actions).
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
from tqdm.auto import tqdm

from controlvla_jax.data import droid, host, normalize, pipeline, rlds, stages, summary

LOW_DIM = rlds.Fields(camera=None, num_objects=0)
WAVE = 32  # files opened at once (one tf.data iterator per wave)
RESERVOIR = 2_000_000  # rows kept for the percentiles (a uniform sample beyond that)
DEGENERATE = 1e-6  # a dimension whose range is this small is passed through, not normalized


class Accumulator:
  """Streaming per-dimension mean / std (Chan et al.'s merge) and a reservoir for percentiles."""

  def __init__(self, dim: int, reservoir: int | None = None, seed: int = 0):
    reservoir = RESERVOIR if reservoir is None else reservoir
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
    self._moments(len(x), x.mean(0), ((x - x.mean(0)) ** 2).sum(0), x.min(0), x.max(0))
    room = self.cap - self._kept
    if room > 0:
      self._chunks.append(x[:room])
      self._kept += len(x[:room])
    if (
      len(x) > room
    ):  # algorithm R: overall row i (0-based) takes a random slot with prob cap/(i+1)
      rows = x[max(room, 0) :]
      first = self.count - len(x) + max(room, 0)
      slots = self.rng.integers(0, first + np.arange(1, len(rows) + 1))
      keep = slots < self.cap
      self.sample[slots[keep]] = rows[keep]

  def merge(self, other: Accumulator) -> None:
    """Adds another accumulator's rows: exact moments; the reservoirs drawn without replacement
    in proportion to the rows behind them (a uniform sample of the union)."""
    if not other.count:
      return
    n_self, ours, theirs = self.count, self.sample, other.sample
    self._moments(other.count, other.mean, other.m2, other.low, other.high)
    if len(ours) + len(theirs) <= self.cap:
      self._chunks, self._kept = [np.concatenate([ours, theirs])], len(ours) + len(theirs)
      return
    k = self.cap
    from_ours = self.rng.hypergeometric(n_self, other.count, k)
    pick = lambda s, m: s[self.rng.choice(len(s), size=m, replace=False)]
    self._chunks = [np.concatenate([pick(ours, from_ours), pick(theirs, k - from_ours)])]
    self._kept = k

  def _moments(self, n: int, mean: np.ndarray, m2: np.ndarray, low, high) -> None:
    delta, total = mean - self.mean, self.count + n
    self.m2 += m2 + delta**2 * self.count * n / total
    self.mean += delta * n / total
    self.low, self.high = np.minimum(self.low, low), np.maximum(self.high, high)
    self.count = total

  def stats(self) -> normalize.Stats:
    if not self.count:
      raise ValueError("cannot compute statistics of zero samples")
    q01, q99 = np.percentile(self.sample, [1.0, 99.0], axis=0)
    return normalize.Stats(
      self.mean.copy(),
      np.sqrt(self.m2 / self.count),
      q01,
      q99,
      self.count,
      self.low.copy(),
      self.high.copy(),
    )


def compute_stats(
  cfg,
  embed_fn=None,
  *,
  process_index: int = 0,
  process_count: int = 1,
  progress: bool = True,
  workers: int | None = None,
) -> normalize.NormStats:
  """NormStats of cfg.data's mixture (every dataset read once, in full).

  For a quick estimate on part of a dataset, slice its split (DatasetSpec.split="train[:1000]").

  Args:
    cfg: ExperimentConfig; cfg.data.action_space picks the representation.
    embed_fn: accepted so call sites can pass the pipeline's arguments; statistics use no text.
    process_index, process_count: statistics of one host's share (default: all the data).
    progress: show a tqdm bar over episodes.
    workers: files read in parallel (default: cfg.data.workers, else one per CPU core).
  """
  del embed_fn
  pipeline.check_config(cfg)
  datasets = [
    _open(cfg, spec, process_index, process_count) for spec in map(host.as_spec, cfg.data.datasets)
  ]
  per_step = pipeline.action_stats_per_step(cfg)
  horizon = cfg.model.action_horizon
  dims = (cfg.model.action_dim * (horizon if per_step else 1), cfg.model.proprio_dim)
  # Per-step rows are T_a times wider: the same number of values kept for the percentiles.
  rows = [RESERVOIR // (horizon if per_step else 1), RESERVOIR]
  total = [
    Accumulator(d, r, seed=cfg.data.seed + i)
    for i, (d, r) in enumerate(zip(dims, rows, strict=True))
  ]
  workers = workers or cfg.data.workers or os.cpu_count() or 1
  with tqdm(
    total=sum(counts.expected for *_, counts in datasets),
    unit="episode",
    disable=not progress,
    desc="norm stats",
  ) as bar:
    for builder, files, counts in datasets:
      stage = stages.EpisodeStage(cfg, counts, (cfg.data.seed, 0, 0), train=False)
      parse = rlds.parser(builder, LOW_DIM)
      for start in range(0, len(files), WAVE):
        for part in _wave(
          builder, parse, stage, files[start : start + WAVE], start, workers, dims, bar, per_step
        ):
          for acc, more in zip(total, part, strict=True):
            acc.merge(more)
      counts.end_pass(0)
  actions = total[0].stats()
  if per_step:
    actions = actions.reshaped((horizon, cfg.model.action_dim))
  return normalize.NormStats(
    actions, total[1].stats(), cfg.data.action_space, cfg.data.normalization
  )


def _open(cfg, spec, process_index: int, process_count: int):
  """(builder, this host's file instructions, Summary) of one dataset."""
  builder = rlds.open_builder(spec.name, spec.data_dir)
  droid.check_schema(builder.info.features, builder.data_dir, cfg.data.image_key, 0)
  files, n = rlds.host_files(builder, spec.split, process_index, process_count)
  return builder, files, summary.Summary(spec.name, n)


def _wave(
  builder, parse, stage, wave: list, start: int, workers: int, dims, bar, per_step=False
) -> list:
  """[(action, proprio) Accumulators] of the files of a wave (the first one is file `start`),
  opened at once and read by `workers` threads, in file order: each file's rows in record
  order, seeded by its name, so neither the waves nor the thread schedule change the result.
  `per_step`: one action row per window, its whole chunk (padded positions repeat the last real
  action, a value the policy is trained toward there), for statistics per chunk position."""
  parts = {
    k: [Accumulator(d, seed=_seed(f.filename) + i) for i, d in enumerate(dims)]
    for k, f in enumerate(wave, start)
  }
  entries = [rlds.Entry(0, k, f) for k, f in enumerate(wave, start)]
  records = rlds.episode_dataset(
    builder, entries, LOW_DIM, parse=parse, files_at_once=len(wave), readers=workers
  )
  for _, k, _, ep in records.as_numpy_iterator():
    w = stage(rlds.Location(0, 0, 0), ep)
    acts, prop = parts[int(k)]
    if per_step:
      acts.add(w["actions"].reshape(len(w["actions"]), acts.mean.shape[0]))
    else:
      acts.add(w["actions"][~w["action_is_pad"]])
    prop.add(w["proprio"].reshape(-1, w["proprio"].shape[-1]))  # every frame of every window
    bar.update(min(1, bar.total - bar.n))
  return [parts[k] for k in sorted(parts)]


def _seed(name: str) -> int:
  return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")


def degenerate_dims(stats: normalize.NormStats, eps: float = DEGENERATE) -> list[str]:
  """ "actions[5]: min = max = 0.0"-style lines for every dimension with (almost) no range."""
  out = []
  for name, s in (("actions", stats.actions), ("proprio", stats.proprio)):
    lo, hi = s.bounds("minmax") if s.min is not None else (s.q01, s.q99)
    lo, hi = np.ravel(lo), np.ravel(hi)  # per-step statistics: flat index k * D + d
    for i in np.flatnonzero(np.asarray(hi) - np.asarray(lo) <= eps):
      out.append(f"{name}[{i}]: range {hi[i] - lo[i]:.3g} (min {lo[i]:.6g}, max {hi[i]:.6g})")
  return out


def fingerprint(stats: normalize.NormStats) -> str:
  """A short hash of the statistics' JSON: the checkpoint keeps it, the server checks it."""
  text = json.dumps(stats.to_json(), sort_keys=True)
  return hashlib.sha256(text.encode()).hexdigest()[:16]
