"""Few-shot datasets held in memory (`data.in_memory`): decoded once, windows gathered by index,
augmentation in JAX on the accelerator, so a fine-tune never waits for a JPEG.

  load     every episode of cfg.data.datasets read once (rlds.read_episodes), checked and trimmed
           as the pipeline does (episodes.check), windowed by the pipeline's own
           windows.make_windows (commanded targets, frame_stride, relative proprio), normalized by
           data/normalize.py; frames decoded and resized once (frames.decode, then the resize
           frames.transform starts with), masks packed (packing.pack_masks)
  Feeder   per step: which windows (an epoch is a seeded permutation of all windows), repeat-frame
           draws (before the first grasp, windows.repeat_draws' rule, with the config's
           probability) and instruction draws on the host, as small index arrays; the frames and
           masks gathered on the accelerator, cropped, rotated and colour-jittered there
           (augment_jax.py) in one jitted call whose output is the global batch on the trainer's
           mesh (data/sharding.global_batch passes it through)

Every draw is a pure function of (data.seed, step, sample index), so a resumed run continues the
exact stream and the batch does not depend on the number of processes. Frames live on the
accelerator up to `data.in_memory_device_bytes`, else in host memory (the host gathers the
batch's frames and the augmentation still runs on the device). Both repeat-frame variants of
every window are built up front (history as recorded, history = current frame), so a draw picks
one; the tf.data path (pipeline.py) stays for DROID-scale pre-training.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable, Iterator, Sequence

import cv2
import jax
import numpy as np

from controlvla_jax import config, keys, types
from controlvla_jax.data import (
  augment_jax,
  droid,
  episodes,
  frames,
  language,
  packing,
  rlds,
  windows,
)
from controlvla_jax.errors import UserError

ORDER, DRAWS, AUGMENT = 1, 2, 3  # purposes of the seeded draws


@dataclasses.dataclass
class Store:
  """A dataset in memory. F frames, W windows, E episodes, U distinct instructions."""

  frames: np.ndarray  # uint8 [F, S, S, 3], resized to the model's size
  mask_bits: np.ndarray | None  # uint8 [F, N, H, ceil(W_m / 8)] (packing.pack_masks), or None
  mask_width: int | None  # W_m
  frame_ids: np.ndarray  # int32 [W, T_o]: the window's frames as recorded
  repeat_ids: np.ndarray  # int32 [W, T_o]: every frame the current one (repeat-frame)
  proprio: np.ndarray  # float32 [W, T_o, D_p], normalized
  repeat_proprio: np.ndarray  # float32 [W, T_o, D_p], normalized, for repeat_ids
  actions: np.ndarray  # float32 [W, T_a, D_a], normalized
  action_is_pad: np.ndarray  # bool [W, T_a]
  repeatable: np.ndarray  # bool [W]: before the episode's first grasp
  episode: np.ndarray  # int32 [W]
  step: np.ndarray  # int32 [W]: the window's decision step in its (trimmed) episode
  file_paths: list[str]  # [E]
  texts: np.ndarray  # float32 [U, D_t]: instruction embeddings
  text_options: np.ndarray  # int32 [E, 3]: each episode's non-empty instructions (padded)
  text_count: np.ndarray  # int32 [E]
  counts: dict  # episodes read, used and skipped (by reason), idle steps trimmed

  @property
  def num_windows(self) -> int:
    return len(self.frame_ids)

  @property
  def frame_bytes(self) -> int:
    return self.frames.nbytes + (0 if self.mask_bits is None else self.mask_bits.nbytes)


def load(cfg, stats, embed_fn: Callable[[Sequence[str]], np.ndarray]) -> Store:
  """Reads, checks, windows and normalizes every episode of cfg.data.datasets once."""
  _check_mixture(cfg)
  acc = _Accumulator(cfg)
  fields = rlds.Fields(cfg.data.image_key, cfg.model.num_objects)
  for spec in cfg.data.datasets:
    spec = config.DatasetSpec(**spec) if isinstance(spec, dict) else spec
    builder = rlds.open_builder(spec.name, spec.data_dir)
    droid.check_schema(
      builder.info.features, builder.data_dir, cfg.data.image_key, cfg.model.num_objects
    )
    files, _ = rlds.host_files(builder, spec.split, 0, 1)  # every process holds the whole set
    for ep in rlds.read_episodes(builder, files, fields):
      acc.add(ep)
  return acc.finish(stats, language.TextEmbeddings(embed_fn, cfg.model.text_dim))


def _check_mixture(cfg) -> None:
  specs = cfg.data.datasets
  if not specs:
    raise UserError("data.datasets is empty", "name the few-shot dataset to hold in memory")
  weights = {float(s["weight"] if isinstance(s, dict) else s.weight) for s in specs}
  if len(weights) > 1:
    raise UserError(
      "data.in_memory reads a mixture as one set of windows, so it takes equal "
      f"weights only (got {sorted(weights)})",
      "give the datasets equal weights, or set data.in_memory=false",
    )


class _Accumulator:
  """Episode after episode -> the Store's tables."""

  def __init__(self, cfg):
    self.cfg, self.size = cfg, cfg.model.vision.image_size
    self.frames, self.masks, self.windows, self.texts, self.paths = [], [], [], [], []
    self.mask_width, self.num_frames = None, 0
    self.counts = collections.Counter()

  def add(self, ep: dict) -> None:
    d = self.cfg.data
    ep = {**ep, "file_path": ep["file_path"].decode()}
    ep, reason, idle = episodes.check(
      ep, success_only=d.success_only, filter_idle=d.filter_idle, threshold=d.idle_threshold
    )
    self.counts["episodes"] += 1
    self.counts["idle_steps"] += idle
    if reason:
      self.counts[f"skipped_{reason}"] += 1
      return
    T = len(ep["pose"])
    self.frames.append(
      np.stack(
        [
          cv2.resize(
            frames.left_cropped(frames.decode(j, self.size), d.image_crop_left),
            (self.size, self.size),
            interpolation=frames.INTERPOLATION[d.resize_interpolation],
          )
          for j in ep["image"]
        ]
      )
    )
    if "masks" in ep:
      packed = packing.pack_masks(ep["masks"])
      if self.mask_width not in (None, packed["width"]):
        raise ValueError(f"masks of {packed['width']} and {self.mask_width} pixels wide in one set")
      self.masks.append(packed["bits"])
      self.mask_width = packed["width"]
    ids = {
      **{k: v for k, v in ep.items() if k != "masks"},
      "image": self.num_frames + np.arange(T, dtype=np.int32),
    }
    if d.start_pose_noise > 0 and d.proprio == "relative":
      # The proprio of a held set is computed once; a fresh start-pose draw per sample is the
      # streaming pipeline's (data/stages.py).
      raise ValueError(
        "data.start_pose_noise > 0 needs the streaming pipeline: set data.in_memory=False "
        "(or data.start_pose_noise=0)"
      )
    w = windows.experiment_windows(ids, self.cfg)
    n = len(w["step"])
    rep = windows.experiment_windows(ids, self.cfg, repeat=np.ones(n, bool))
    w["repeat_ids"], w["repeat_proprio"] = rep["image"], rep["proprio"]
    # windows.repeat_draws with probability 1 is its eligibility: before the first grasp.
    w["repeatable"] = windows.repeat_draws(ep, n, 1.0, np.random.default_rng(0))
    w["episode"] = np.full(n, len(self.texts), np.int32)
    self.windows.append(w)
    # the non-empty instructions (language.pick_instructions draws among them), or ""
    texts = [t.decode() if isinstance(t, bytes) else str(t) for t in ep["instructions"]]
    self.texts.append([t for t in texts if t.strip()] or [""])
    self.paths.append(ep["file_path"])
    self.num_frames += T
    self.counts["used"] += 1

  def finish(self, stats, texts: language.TextEmbeddings) -> Store:
    if not self.windows:
      raise UserError(
        f"no usable episodes to hold in memory ({dict(self.counts)})",
        "check data.datasets, data.success_only and data.filter_idle",
      )
    w = {k: np.concatenate([x[k] for x in self.windows]) for k in self.windows[0]}
    distinct = sorted({t for ts in self.texts for t in ts})
    index = {t: i for i, t in enumerate(distinct)}
    options = np.zeros((len(self.texts), 3), np.int32)
    for e, ts in enumerate(self.texts):
      options[e, : len(ts)] = [index[t] for t in ts[:3]]
    return Store(
      frames=np.concatenate(self.frames),
      mask_bits=np.concatenate(self.masks) if self.masks else None,
      mask_width=self.mask_width,
      frame_ids=w["image"].astype(np.int32),
      repeat_ids=w["repeat_ids"].astype(np.int32),
      proprio=stats.normalize_proprio(w["proprio"]),
      repeat_proprio=stats.normalize_proprio(w["repeat_proprio"]),
      actions=stats.normalize_actions(w["actions"]),
      action_is_pad=w["action_is_pad"],
      repeatable=w["repeatable"],
      episode=w["episode"],
      step=w["step"],
      file_paths=self.paths,
      texts=texts(distinct),
      text_options=options,
      text_count=np.asarray([min(len(t), 3) for t in self.texts], np.int32),
      counts=dict(self.counts),
    )


def generator(seed: int, purpose: int, *index: int) -> np.random.Generator:
  return np.random.Generator(
    np.random.PCG64(np.random.SeedSequence([int(seed) % 2**63, purpose, *map(int, index)]))
  )


class Feeder:
  """Global batches of a Store for step after step (see the module docstring).

  Args:
    cfg: the run's config (data.batch_size, seed, augmentation, repeat_frame_prob).
    store: the dataset.
    mesh: the trainer's mesh (the batch comes out split over it as the step expects).
  """

  def __init__(self, cfg, store: Store, mesh: jax.sharding.Mesh):
    from controlvla_jax import mesh as mesh_lib

    self.cfg, self.store = cfg, store
    self.batch = cfg.data.batch_size
    self.replicated = mesh_lib.replicated(mesh)
    self.on_device = store.frame_bytes <= cfg.data.in_memory_device_bytes
    place = lambda x: None if x is None else jax.device_put(x, self.replicated)
    self.tables = (place(store.frames), place(store.mask_bits)) if self.on_device else None
    self._orders: dict[int, np.ndarray] = {}
    self._assemble = jax.jit(
      functools.partial(_assemble, _augment_options(cfg), store.mask_width),
      out_shardings=mesh_lib.batch_sharding(mesh),
    )

  def order(self, epoch: int) -> np.ndarray:
    """The windows of one epoch, in its seeded order."""
    if epoch not in self._orders:
      self._orders = {e: o for e, o in self._orders.items() if e >= epoch - 1}
      self._orders[epoch] = generator(self.cfg.data.seed, ORDER, epoch).permutation(
        self.store.num_windows
      )
    return self._orders[epoch]

  def rows(self, step: int) -> dict[str, np.ndarray]:
    """The host's part of step `step`: window, frame and instruction choices, and the small
    per-window arrays (proprio, actions, pad, text embedding)."""
    s, b, w = self.store, self.batch, self.store.num_windows
    position = step * b + np.arange(b)
    epoch, slot = np.divmod(position, w)
    win = np.asarray([self.order(int(e))[k] for e, k in zip(epoch, slot, strict=True)])
    u = generator(self.cfg.data.seed, DRAWS, step).random((2, b))
    repeat = (u[0] < self.cfg.data.repeat_frame_prob) & s.repeatable[win]
    ep = s.episode[win]
    text = s.text_options[ep, np.minimum((u[1] * s.text_count[ep]).astype(np.int32), 2)]
    return {
      "window": win,
      "repeat": repeat,
      "frame_ids": np.where(repeat[:, None], s.repeat_ids[win], s.frame_ids[win]),
      "proprio": np.where(repeat[:, None, None], s.repeat_proprio[win], s.proprio[win]),
      "actions": s.actions[win],
      "action_is_pad": s.action_is_pad[win],
      "text_embedding": s.texts[text],
    }

  def __call__(self, step: int) -> types.Batch:
    """The global batch of `step` (dispatched, not waited for)."""
    r = self.rows(step)
    ids = r["frame_ids"]
    if self.on_device:
      frames_, bits = self.tables
    else:  # the host gathers this batch's frames; they still augment on the device
      flat = ids.reshape(-1)
      frames_ = jax.device_put(self.store.frames[flat], self.replicated)
      bits = (
        None
        if self.store.mask_bits is None
        else jax.device_put(self.store.mask_bits[flat], self.replicated)
      )
      ids = np.arange(ids.size, dtype=np.int32).reshape(ids.shape)
    small = {k: r[k] for k in ("proprio", "actions", "action_is_pad", "text_embedding")}
    small, ids = jax.device_put((small, ids), self.replicated)
    return self._assemble(frames_, bits, ids, small, np.int32(step))

  def batches(self, start: int) -> Iterator[types.Batch]:
    step = start
    while True:
      yield self(step)
      step += 1


@dataclasses.dataclass(frozen=True)
class _AugmentOptions:
  augment: bool
  crop_scale: float
  rotation_deg: float
  color_jitter: tuple[float, float, float, float]
  seed: int


def _augment_options(cfg) -> _AugmentOptions:
  d = cfg.data
  return _AugmentOptions(d.augment, d.crop_scale, d.rotation_deg, tuple(d.color_jitter), d.seed)


def _assemble(opts: _AugmentOptions, mask_width, frames_FxSxSx3, bits, ids_BxT, small, step):
  """The jitted part: gather frames (and masks) and augment them, one key per window."""
  b = ids_BxT.shape[0]
  images = frames_FxSxSx3[ids_BxT]
  mask_bits = None if bits is None else bits[ids_BxT]
  if opts.augment:
    rng = jax.random.fold_in(jax.random.fold_in(jax.random.key(opts.seed), AUGMENT), step)
    p = augment_jax.sample_params(
      keys.per_sample(rng, b), opts.crop_scale, opts.rotation_deg, opts.color_jitter
    )
  else:
    p = augment_jax.eval_params(b, opts.crop_scale)
  image, masks = augment_jax.transform(images, mask_bits, mask_width, p)
  obs = types.Observation(
    image=image,
    proprio=small["proprio"],
    text_embedding=small["text_embedding"],
    object_masks=masks,
  )
  return types.Batch(obs, small["actions"], small["action_is_pad"])


def batches(cfg, stats, embed_fn) -> Callable[[int], Iterator[types.Batch]]:
  """The trainer's data source for `data.in_memory`: start step -> global batches."""
  from controlvla_jax import mesh as mesh_lib

  def make(start: int) -> Iterator[types.Batch]:
    store = load(cfg, stats, embed_fn)
    feeder = Feeder(cfg, store, mesh_lib.make_mesh(cfg.train.fsdp))
    if jax.process_index() == 0:
      print(
        f"in memory: {store.counts.get('used', 0)} episodes ({dict(store.counts)}), "
        f"{store.num_windows} windows, {store.frame_bytes / 2**20:.0f} MB of frames on the "
        f"{'accelerator' if feeder.on_device else 'host'}",
        flush=True,
      )
    return feeder.batches(start)

  return make
