"""The input pipeline: RLDS episodes -> windows -> frames -> normalized per-host batches.

  read this host's episodes (rlds.EpisodeReader: seeded file order, passes closed with their
  summary) -> check, trim and window each one (stages.EpisodeStage) -> shuffle pools
  (stages.pooled) -> mix datasets by weight (randomness.mixture_sources) -> decode/resize/augment
  (stages.FrameStage, worker threads, in order) -> batch (this module) -> normalize + embed text

Every stage passes dicts of named fields. Every random choice is keyed by its place in the
stream (randomness.py), and the parallel stages keep their order, so a config and seed give the
same batches bit for bit; `Batches.position()` after any batch continues the stream exactly
(position.py). TensorFlow only reads and parses records; the numerics are NumPy functions that
the server and the statistics share.
"""

from __future__ import annotations

import atexit
import os
import queue
import threading
import weakref
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from controlvla_jax import config, types
from controlvla_jax.data import (
  actions,
  droid,
  language,
  parallel,
  position as position_lib,
  randomness,
  rlds,
  stages,
  summary,
)

PREFETCH = 2  # finished batches held ahead of the trainer
# Open batch iterators, closed at exit: workers blocked on the GIL of an exiting interpreter
# would otherwise hang it.
_OPEN: weakref.WeakSet[Batches] = weakref.WeakSet()
atexit.register(lambda: [b.close() for b in list(_OPEN)])


def make_dataset(cfg, stats, embed_fn: Callable[[Sequence[str]], np.ndarray], *,
                 train: bool = True, process_index: int | None = None,
                 process_count: int | None = None, position: dict | None = None,
                 prefetch: int = PREFETCH) -> Batches:
  """Per-host batches of `cfg.data.batch_size // process_count` windows (see types.Batch).

  Args:
    cfg: ExperimentConfig; reads cfg.data and the shapes in cfg.model.
    stats: NormStats in cfg.data.action_space.
    embed_fn: instructions -> float32 [N, cfg.model.text_dim]; called once per distinct one.
    train: shuffle, augment (if cfg.data.augment) and repeat forever; False: one pass in file
      order without augmentation (evaluation).
    process_index, process_count: this host's shard; default jax.process_index() / _count().
    position: where to continue a training stream (`Batches.position()` of an earlier run);
      also settable with `Batches.restore` before the first batch.
    prefetch: batches made ahead by a background thread; 0 makes each one when it is asked
      for (in the caller's thread: what it reads is then exactly what the batches need).
  """
  pi, pc = _process(process_index, process_count)
  check_config(cfg, stats)
  if cfg.data.batch_size % pc:
    raise ValueError(f"data.batch_size {cfg.data.batch_size} is not divisible by {pc} processes")
  host = Host(cfg, train, pi, pc)
  batches = Batches(host, stats, language.TextEmbeddings(embed_fn, cfg.model.text_dim), prefetch)
  if position is not None:
    batches.restore(position)
  return batches


def check_config(cfg, stats=None) -> None:
  """One clear error where the model's dimensions disagree with the action space or the stats."""
  space, m = cfg.data.action_space, cfg.model
  d = actions.dims(space)
  keys = actions.proprio_keys(cfg.data.proprio, space)
  if (m.action_dim, m.proprio_dim) != (d, sum(keys)):
    raise ValueError(f"data.action_space={space!r} and data.proprio={cfg.data.proprio!r} give "
                     f"action_dim={d}, proprio_dim={sum(keys)}, but the model has "
                     f"action_dim={m.action_dim}, proprio_dim={m.proprio_dim}")
  if cfg.data.proprio == "relative" and m.proprio_keys != keys:
    raise ValueError(f"data.proprio='relative' is {len(keys)} keys {keys}: set "
                     f"model.proprio_keys={keys}")
  if not cfg.data.datasets:
    raise ValueError("data.datasets is empty: name at least one DatasetSpec(name, data_dir)")
  if stats is not None:
    shapes = (stats.actions.mean.shape, stats.proprio.mean.shape)
    if stats.action_space != space or shapes != ((d,), (sum(keys),)):
      raise ValueError(f"norm statistics are for {stats.action_space!r} with shapes {shapes}; "
                       f"the config needs {space!r} with ({d},), ({sum(keys)},): recompute them with "
                       "`controlvla stats`")


class Host:
  """This host's datasets, opened and checked once; `windows(position)` streams them."""

  def __init__(self, cfg, train: bool, process_index: int, process_count: int):
    self.cfg, self.train, self.pi, self.pc = cfg, train, process_index, process_count
    self.specs = [_as_spec(s) for s in cfg.data.datasets]
    self.ids = position_lib.source_ids(self.specs)
    fields = rlds.Fields(cfg.data.image_key, cfg.model.num_objects)
    self.readers, self.stages, self.summaries = [], [], []
    for source, spec in enumerate(self.specs):
      builder = rlds.open_builder(spec.name, spec.data_dir)
      droid.check_schema(builder.info.features, builder.data_dir, cfg.data.image_key,
                         cfg.model.num_objects)
      files, n = rlds.host_files(builder, spec.split, process_index, process_count)
      counts = summary.Summary(spec.name, n, f" (process {process_index}/{process_count})")
      key = (cfg.data.seed, process_index, source)
      self.readers.append(rlds.EpisodeReader(builder, files, fields, counts, key=key, shuffle=train,
                                             repeat=train, deterministic=cfg.data.deterministic))
      self.stages.append(stages.EpisodeStage(cfg, counts, key, train))
      self.summaries.append(counts)
    self.frames = stages.FrameStage(cfg, train and cfg.data.augment, self.summaries,
                                    (cfg.data.seed, process_index))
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
    decoded = parallel.parallel_map(self.frames, self._counted(self.windows(position)), workers=workers,
                                    depth=max(2 * local, 4 * workers), ordered=d.deterministic)
    rows = []
    for window, frames in decoded:
      if self.train:
        position_lib.advance(position, self.ids, window)
      if frames is not None:
        rows.append({**frames, **{k: window[k] for k in BATCH_FIELDS}})
      if len(rows) == local:
        yield _stack(rows), (_copy(position) if self.train else None)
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


def _copy(position: dict) -> dict:
  return {**position, "sources": {k: dict(v) for k, v in position["sources"].items()}}


def window_stream(cfg, *, train: bool, process_index: int = 0, process_count: int = 1):
  """(this host's windows before the frame stage, one Summary per dataset): for inspection.

  Each window: the EpisodeStage fields of one window (images still encoded), its place
  (source, pool, offset, pool_size, next) and its `index` in the host's stream.
  """
  host = Host(cfg, train, process_index, process_count)
  return host.windows(host.start()), host.summaries


def _as_spec(spec) -> config.DatasetSpec:
  """A DatasetSpec; `--set data.datasets='[{"name": ..., "data_dir": ...}]'` gives dicts."""
  return config.DatasetSpec(**spec) if isinstance(spec, dict) else spec


def _process(index, count) -> tuple[int, int]:
  if index is None or count is None:
    import jax

    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
  if not 0 <= index < count:
    raise ValueError(f"process_index {index} is not in [0, {count})")
  return index, count


class Batches(Iterator[types.Batch]):
  """NumPy per-host batches, made ahead by one background thread.

  `position()` is where the stream stands after the last batch handed out (None in
  evaluation); `restore(position)` before the first batch continues a saved one. `summaries`
  holds each dataset's bad-data counts, `frames` the frame stage (windows_decoded). Close it (or
  use it as a context manager) when done: its threads run NumPy stages and must stop before the
  interpreter exits (open ones are closed at exit).
  """

  def __init__(self, host: Host, stats, texts: language.TextEmbeddings, prefetch: int = PREFETCH):
    self.host, self._stats, self._texts, self._prefetch = host, stats, texts, prefetch
    self.summaries, self.frames = host.summaries, host.frames
    self._position = host.start() if host.train else None
    self._queue: queue.Queue = queue.Queue(max(prefetch, 1))
    self._stop, self._thread, self._closed = threading.Event(), None, False
    self._inline = None  # the batch generator itself when prefetch=0
    _OPEN.add(self)

  def position(self) -> dict | None:
    return None if self._position is None else _copy(self._position)

  def restore(self, position: dict) -> None:
    if self._thread is not None or self._inline is not None:
      raise RuntimeError("restore() must come before the first batch")
    self._position = position_lib.resume(position, self.host.ids, self.host.pi, self.host.pc)

  def close(self) -> None:
    self._closed = True
    self._stop.set()
    if self._inline is not None:
      self._inline.close()
    while self._thread is not None and self._thread.is_alive():
      try:  # unblock the producer, then let it close its stages
        self._queue.get(timeout=0.05)
      except queue.Empty:
        pass
    _OPEN.discard(self)

  def __enter__(self) -> Batches:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def _next_raw(self) -> tuple[dict, dict | None]:
    if not self._prefetch:
      if self._inline is None:
        self._inline = self.host.batches(self._position or self.host.start())
      return next(self._inline)
    if self._thread is None:
      self._thread = threading.Thread(target=self._produce, args=(self._position,), daemon=True,
                                      name="input-pipeline")
      self._thread.start()
    item = self._queue.get()
    if isinstance(item, BaseException):
      self._closed = True
      raise item
    return item

  def _produce(self, start: dict | None) -> None:
    source = self.host.batches(start or self.host.start())
    try:
      for item in source:
        while not self._stop.is_set():
          try:
            self._queue.put(item, timeout=0.1)
            break
          except queue.Full:
            pass
        if self._stop.is_set():
          return
      self._queue.put(StopIteration())
    except BaseException as e:  # noqa: BLE001 - handed to the consumer, raised there
      self._queue.put(e)
    finally:
      source.close()

  def __next__(self) -> types.Batch:
    if self._closed:
      raise StopIteration
    x, self._position = self._next_raw()
    obs = types.Observation(
        image=x["image"], proprio=self._stats.normalize_proprio(x["proprio"]),
        text_embedding=self._texts([str(t) for t in x["instruction"]]), object_masks=x.get("masks"))
    return types.Batch(obs, self._stats.normalize_actions(x["actions"]), x["action_is_pad"])
