"""A run's length from its data: `train.epochs` passes over the windows the pipeline will make.

The released fine-tuning budget is 801 epochs, where an epoch is one window per recorded step of
every demo (its sampler starts a window at every raw step, whatever the frame stride), at an
effective batch of 64 (32 x 2 accumulation). Counting the windows needs only the low-dim
features: the same reader as the statistics (data/stats.py), with the same episode checks, idle
trimming and target offset, so the count is exactly the number of windows the training stream
holds per pass.
"""

from __future__ import annotations

import dataclasses
import math

from controlvla_jax.data import host, rlds, stages, summary


@dataclasses.dataclass(frozen=True)
class Budget:
  """How a run's step count was computed."""

  episodes: int  # usable episodes (after the checks)
  windows: int  # training windows per pass over them
  epochs: float
  batch_size: int

  @property
  def steps(self) -> int:
    return max(math.ceil(self.epochs * self.windows / self.batch_size), 1)

  def describe(self) -> str:
    return (
      f"{self.steps:,d} steps = ceil({self.epochs:g} epochs x {self.windows:,d} windows "
      f"({self.episodes} demos) / batch {self.batch_size})"
    )


def count_windows(cfg) -> tuple[int, int]:
  """(usable episodes, windows per pass) of cfg.data's mixture, from low-dim features only."""
  from controlvla_jax.data import stats  # the statistics' reader (TensorFlow, imported lazily)

  episodes = windows = 0
  for spec in map(host.as_spec, cfg.data.datasets):
    builder = rlds.open_builder(spec.name, spec.data_dir)
    files, n = rlds.host_files(builder, spec.split, 0, 1)
    counts = summary.Summary(spec.name, n)
    stage = stages.EpisodeStage(cfg, counts, (cfg.data.seed, 0, 0), train=False)
    entries = [rlds.Entry(0, k, f) for k, f in enumerate(files)]
    parse = rlds.parser(builder, stats.LOW_DIM)
    records = rlds.episode_dataset(builder, entries, stats.LOW_DIM, parse=parse)
    for _, _, _, ep in records.as_numpy_iterator():
      w = len(stage(rlds.Location(0, 0, 0), ep)["step"])
      episodes, windows = episodes + (w > 0), windows + w
  return episodes, windows


def budget(cfg) -> Budget | None:
  """The run's Budget when cfg.train.epochs is set (the data counted now), else None."""
  if cfg.train.epochs <= 0:
    return None
  episodes, windows = count_windows(cfg)
  if not windows:
    raise ValueError(f"train.epochs={cfg.train.epochs:g}, but the data holds no training window")
  return Budget(episodes, windows, cfg.train.epochs, cfg.data.batch_size)


def resolve(cfg):
  """-> (cfg with train.steps from its epochs, the Budget or None). Leaves cfg as it is when
  train.epochs is 0."""
  b = budget(cfg)
  if b is None:
    return cfg, None
  return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=b.steps)), b
