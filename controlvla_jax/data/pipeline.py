"""The input pipeline: RLDS episodes -> windows -> frames -> normalized per-host batches.

  read this host's episodes (rlds.EpisodeReader: seeded file order, passes closed with their
  summary) -> check, trim and window each one (stages.EpisodeStage) -> shuffle pools
  (stages.pooled) -> mix datasets by weight (randomness.mixture_sources) -> decode/resize/augment
  (stages.FrameStage, worker threads, in order) -> batch (host.py) -> normalize + embed text
  (batches.py)

Every stage passes dicts of named fields. Every random choice is keyed by its place in the
stream (randomness.py), and the parallel stages keep their order, so a config and seed give the
same batches bit for bit; `Batches.position()` after any batch continues the stream exactly
(position.py). TensorFlow only reads and parses records; the numerics are NumPy functions that
the server and the statistics share. This module assembles them: host.py holds a host's
streams, batches.py the batch iterator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from controlvla_jax.data import actions, language
from controlvla_jax.data.batches import PREFETCH, Batches
from controlvla_jax.data.host import Host, as_spec


def make_dataset(
  cfg,
  stats,
  embed_fn: Callable[[Sequence[str]], np.ndarray],
  *,
  train: bool = True,
  process_index: int | None = None,
  process_count: int | None = None,
  position: dict | None = None,
  prefetch: int = PREFETCH,
) -> Batches:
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


ACTION_STATS = ("pooled", "per_step")


def action_stats_per_step(cfg) -> bool:
  """Whether cfg.data.action_stats asks for one range per chunk position."""
  if cfg.data.action_stats not in ACTION_STATS:
    raise ValueError(f"data.action_stats={cfg.data.action_stats!r}: expected one of {ACTION_STATS}")
  return cfg.data.action_stats == "per_step"


def check_config(cfg, stats=None) -> None:
  """One clear error where the model's dimensions disagree with the action space or the stats."""
  space, m = cfg.data.action_space, cfg.model
  d = actions.dims(space)
  keys = actions.proprio_keys(cfg.data.proprio, space)
  per_step = action_stats_per_step(cfg)
  if (m.action_dim, m.proprio_dim) != (d, sum(keys)):
    raise ValueError(
      f"data.action_space={space!r} and data.proprio={cfg.data.proprio!r} give "
      f"action_dim={d}, proprio_dim={sum(keys)}, but the model has "
      f"action_dim={m.action_dim}, proprio_dim={m.proprio_dim}"
    )
  if cfg.data.proprio == "relative" and m.proprio_keys != keys:
    raise ValueError(
      f"data.proprio='relative' is {len(keys)} keys {keys}: set model.proprio_keys={keys}"
    )
  if not cfg.data.datasets:
    raise ValueError("data.datasets is empty: name at least one DatasetSpec(name, data_dir)")
  if stats is not None:
    shapes = (stats.actions.mean.shape, stats.proprio.mean.shape)
    want = (m.action_horizon, d) if per_step else (d,)
    if stats.action_space != space or shapes != (want, (sum(keys),)):
      raise ValueError(
        f"norm statistics are for {stats.action_space!r} with shapes {shapes}; "
        f"the config needs {space!r} with {want}, ({sum(keys)},) "
        f"(data.action_stats={cfg.data.action_stats!r}): recompute them with `controlvla stats`"
      )


def window_stream(cfg, *, train: bool, process_index: int = 0, process_count: int = 1):
  """(this host's windows before the frame stage, one Summary per dataset): for inspection.

  Each window: the EpisodeStage fields of one window (images still encoded), its place
  (source, pool, offset, pool_size, next) and its `index` in the host's stream.
  """
  host = Host(cfg, train, process_index, process_count)
  return host.windows(host.start()), host.summaries


def _process(index, count) -> tuple[int, int]:
  if index is None or count is None:
    import jax

    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
  if not 0 <= index < count:
    raise ValueError(f"process_index {index} is not in [0, {count})")
  return index, count


__all__ = [
  "PREFETCH",
  "Batches",
  "Host",
  "as_spec",
  "check_config",
  "make_dataset",
  "window_stream",
]
