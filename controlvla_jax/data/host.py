"""One host's share of the mixture, opened and checked once: its datasets' readers and stages,
the stream of windows from any position, and raw batches with the position after each.

The batch fields (NumPy, this host's rows B): image uint8 [B, T_o, S, S, 3], masks uint8
[B, T_o, N, S, S] (with the object branch), proprio f32 [B, T_o, D], actions f32 [B, T_a, D],
action_is_pad bool [B, T_a], instruction str [B]; unnormalized (batches.Batches normalizes).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from controlvla_jax import config
from controlvla_jax.data import (
  droid,
  parallel,
  position as position_lib,
  randomness,
  rlds,
  stages,
  summary,
)


class Host:
  """This host's datasets, opened and checked once; `windows(position)` streams them."""

  def __init__(self, cfg, train: bool, process_index: int, process_count: int):
    self.cfg, self.train, self.pi, self.pc = cfg, train, process_index, process_count
    self.specs = [as_spec(s) for s in cfg.data.datasets]
    self.ids = position_lib.source_ids(self.specs)
    fields = rlds.Fields(cfg.data.image_key, cfg.model.num_objects)
    self.readers, self.stages, self.summaries = [], [], []
    for source, spec in enumerate(self.specs):
      builder = rlds.open_builder(spec.name, spec.data_dir)
      droid.check_schema(
        builder.info.features, builder.data_dir, cfg.data.image_key, cfg.model.num_objects
      )
      files, n = rlds.host_files(builder, spec.split, process_index, process_count)
      counts = summary.Summary(spec.name, n, f" (process {process_index}/{process_count})")
      key = (cfg.data.seed, process_index, source)
      self.readers.append(
        rlds.EpisodeReader(
          builder,
          files,
          fields,
          counts,
          key=key,
          shuffle=train,
          repeat=train,
          deterministic=cfg.data.deterministic,
          bad_shards=cfg.data.bad_shards,
        )
      )
      self.stages.append(stages.EpisodeStage(cfg, counts, key, train))
      self.summaries.append(counts)
    self.frames = stages.FrameStage(
      cfg, train and cfg.data.augment, self.summaries, (cfg.data.seed, process_index)
    )
    self.windows_to_frames = 0  # windows handed to the frame stage (each is decoded)

  def start(self) -> dict:
    return position_lib.start(self.ids, self.pi, self.pc)

  def source(self, i: int, at: dict) -> Iterator[dict]:
    """Windows of dataset i from a source position ({epoch, slot, record, offset})."""
    reader, stage = self.readers[i], self.stages[i]
    loc = rlds.Location(at["epoch"], at["slot"], at["record"])
    episodes = ((loc, stage(loc, ep)) for loc, ep in reader.episodes(loc))
    key = (self.cfg.data.seed, self.pi, i) if self.train else None
    pool = self.cfg.data.shuffle_buffer if self.train else 1
    return stages.pooled(episodes, source=i, pool_windows=pool, key=key, skip=at["offset"])

  def windows(self, position: dict) -> Iterator[dict]:
    """The host's stream of windows, each with its `index`, from `position`."""
    streams = [self.source(i, position["sources"][k]) for i, k in enumerate(self.ids)]
    index = position["index"]
    if not self.train:
      for stream in streams:
        for w in stream:
          yield {**w, "index": index}
          index += 1
      return
    weights = np.array([s.weight for s in self.specs])
    while True:
      for s in randomness.mixture_sources(self.cfg.data.seed, self.pi, weights, index, 256):
        yield {**next(streams[s]), "index": index}
        index += 1

  def batches(self, position: dict) -> Iterator[tuple[dict, dict | None]]:
    """(raw batch: fields [B, ...], the position after it) from `position`."""
    d = self.cfg.data
    workers = d.workers or os.cpu_count() or 1
    local = d.batch_size // self.pc
    position = position_lib.resume(position, self.ids, self.pi, self.pc)
    windows = self._counted(self.windows(position))
    decoded = parallel.parallel_map(
      self.frames,
      windows,
      workers=workers,
      depth=max(2 * local, 4 * workers),
      ordered=d.deterministic,
    )
    rows, furthest = [], (None if d.deterministic else {})
    for window, frames in decoded:
      if self.train:
        position_lib.advance(position, self.ids, window, furthest)
      if frames is not None:
        rows.append({**frames, **{k: window[k] for k in BATCH_FIELDS}})
      if len(rows) == local:
        yield _stack(rows), (position_lib.copy(position) if self.train else None)
        rows = []
    if rows and not self.train:
      yield _stack(rows), None

  def _counted(self, windows: Iterator[dict]) -> Iterator[dict]:
    for w in windows:
      self.windows_to_frames += 1
      yield w


BATCH_FIELDS = ("proprio", "actions", "action_is_pad", "instruction")


def _stack(rows: list[dict]) -> dict:
  return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def as_spec(spec) -> config.DatasetSpec:
  """A DatasetSpec; `--set data.datasets='[{"name": ..., "data_dir": ...}]'` gives dicts."""
  return config.DatasetSpec(**spec) if isinstance(spec, dict) else spec
