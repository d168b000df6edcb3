"""The input pipeline: RLDS episodes -> windows -> frames -> normalized per-host batches.

  read this host's episodes (rlds.py) -> check, filter and window each one (stages.EpisodeStage,
  windows.py) -> mix datasets by weight -> shuffle encoded windows -> decode/resize/augment
  (stages.FrameStage, frames.py; parallel) -> batch -> normalize + embed text (NumPy)

TensorFlow only reads and moves bytes, on the host (rlds.import_tf); the numerics are NumPy
functions that the server and the statistics share. Training streams repeat forever; each pass
over a dataset ends with a bad-data summary line (summary.py).
"""

from __future__ import annotations

import atexit
import weakref
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from controlvla_jax import config, types
from controlvla_jax.data import actions, droid, language, rlds, stages, summary

# Open batch iterators, closed at exit: TF workers blocked on the GIL of an exiting interpreter
# would otherwise hang it.
_OPEN: weakref.WeakSet[Batches] = weakref.WeakSet()
atexit.register(lambda: [b.close() for b in list(_OPEN)])


def make_dataset(cfg, stats, embed_fn: Callable[[Sequence[str]], np.ndarray], *,
                 train: bool = True, process_index: int | None = None,
                 process_count: int | None = None) -> Batches:
  """Per-host batches of `cfg.data.batch_size // process_count` windows (see types.Batch).

  Args:
    cfg: ExperimentConfig; reads cfg.data and the shapes in cfg.model.
    stats: NormStats in cfg.data.action_space.
    embed_fn: instructions -> float32 [N, cfg.model.text_dim]; called once per distinct one.
    train: shuffle, augment (if cfg.data.augment) and repeat forever; False: one deterministic
      pass without augmentation (eval, statistics).
    process_index, process_count: this host's shard; default jax.process_index() / _count().
  """
  pi, pc = _process(process_index, process_count)
  check_config(cfg, stats)
  if cfg.data.batch_size % pc:
    raise ValueError(f"data.batch_size {cfg.data.batch_size} is not divisible by {pc} processes")
  ds, summaries = window_dataset(cfg, train=train, process_index=pi, process_count=pc)
  frame_stage = stages.FrameStage(cfg, train and cfg.data.augment, summaries)
  ds = frame_stage.apply(ds, deterministic=not train)
  ds = ds.batch(cfg.data.batch_size // pc, drop_remainder=train).prefetch(2)
  return Batches(ds, stats, language.TextEmbeddings(embed_fn, cfg.model.text_dim), summaries)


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


def window_dataset(cfg, *, train: bool, process_index: int = 0, process_count: int = 1):
  """tf.data of this host's windows, images still encoded, unnormalized; mixed and shuffled.

  Each element: image [T_o] string (JPEG), proprio f32 [T_o, D], actions f32 [T_a, D],
  action_is_pad bool [T_a], instruction string, seed int64, file_path string, step int32,
  source int32 (the dataset's index); with the object branch also masks uint8
  [T_o, N, H, ceil(W/8)] (np.packbits along W) and mask_width int32 (= W).
  Returns (dataset, one Summary per dataset).
  """
  tf = rlds.import_tf()
  streams, summaries = [], []
  specs = [_as_spec(s) for s in cfg.data.datasets]
  for source, spec in enumerate(specs):
    builder = rlds.open_builder(spec.name, spec.data_dir)
    droid.check_schema(builder.info.features, builder.data_dir, cfg.data.image_key,
                       cfg.model.num_objects)
    files, n = rlds.host_files(builder, spec.split, process_index, process_count)
    seed = _seed(cfg.data.seed, process_index, source)
    eps = rlds.read_episodes(builder, files, image_key=cfg.data.image_key,
                             num_objects=cfg.model.num_objects, train=train, seed=seed)
    counts = summary.Summary(spec.name, n, f" (process {process_index}/{process_count})")
    stage = stages.EpisodeStage(cfg, source, counts, train, seed)
    streams.append((eps.repeat() if train else eps).map(stage.tf_map).unbatch())
    summaries.append(counts)
  ds = rlds.mix(streams, [s.weight for s in specs], train=train, seed=cfg.data.seed)
  if train:
    ds = ds.shuffle(cfg.data.shuffle_buffer, seed=_seed(cfg.data.seed, process_index, -1))
  return ds.prefetch(tf.data.AUTOTUNE), summaries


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


def _seed(seed: int, process_index: int, source: int) -> int:
  """Independent streams per (config seed, host, dataset): hosts never repeat each other."""
  return int(np.random.SeedSequence([seed, process_index, source + 1]).generate_state(1)[0])


class Batches(Iterator[types.Batch]):
  """NumPy per-host batches; `summaries` holds each dataset's bad-data counts.

  Close it (or use it as a context manager) when done with a training stream: its TF workers
  run NumPy stages and must stop before the interpreter exits (open ones are closed at exit).
  """

  def __init__(self, ds, stats, texts: language.TextEmbeddings, summaries: list):
    self._it, self._stats, self._texts = ds.as_numpy_iterator(), stats, texts
    self.summaries = summaries
    _OPEN.add(self)

  def close(self) -> None:
    self._it = None  # the TF iterator stops its workers when it is freed
    _OPEN.discard(self)

  def __enter__(self) -> Batches:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def __next__(self) -> types.Batch:
    if self._it is None:
      raise StopIteration
    x = next(self._it)
    obs = types.Observation(
        image=x["image"], proprio=self._stats.normalize_proprio(x["proprio"]),
        text_embedding=self._texts([s.decode() for s in x["instruction"]]),
        object_masks=x.get("masks"))
    return types.Batch(obs, self._stats.normalize_actions(x["actions"]), x["action_is_pad"])
