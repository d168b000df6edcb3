"""The pipeline's NumPy stages; each takes and gives dicts of named fields.

  EpisodeStage  episode (rlds.py's layout) at a Location -> its windows, fields [W, ...]:
                image [W, T_o] bytes, proprio f32 [W, T_o, D], actions f32 [W, T_a, D],
                action_is_pad bool [W, T_a], step int32 [W], instruction [W] str,
                file_path [W] str, and with masks: masks uint8 [W, T_o, N, H, ceil(W_m / 8)]
                (packing.pack_masks) and mask_width int32 [W]
  pooled        windows of consecutive episodes -> one window at a time in a seeded order
                (a shuffle pool), each with its place: source, pool (the Location of the pool's
                first episode), offset, pool_size, next (the Location after the pool)
  FrameStage    one window -> {"image": uint8 [T_o, S, S, 3], "masks": uint8 [T_o, N, S, S]},
                or None when a frame does not decode (counted; the window is dropped)
Randomness comes from randomness.generator, keyed by where the choice is made.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np

from controlvla_jax.data import (
  episodes,
  frames,
  language,
  packing,
  randomness,
  rlds,
  summary,
  windows,
)


class EpisodeStage:
  """Checks, trims, filters and windows one dataset's episodes."""

  def __init__(self, cfg, counts: summary.Summary, key: tuple[int, int, int], train: bool):
    self.cfg, self.counts, self.key, self.train = cfg, counts, key, train

  def __call__(self, loc: rlds.Location, ep: dict) -> dict:
    d = self.cfg.data
    ep = {**ep, "file_path": ep["file_path"].decode()}
    ep, reason, idle = episodes.check(
      ep, success_only=d.success_only, filter_idle=d.filter_idle, threshold=d.idle_threshold
    )
    if reason:
      ep = {k: v if k in ("file_path", "instructions") else v[:0] for k, v in ep.items()}
    seed, host, source = self.key
    rng = randomness.generator(seed, randomness.EPISODE, host, source, *loc) if self.train else None
    repeat = noise = None
    n_windows = max(len(ep["pose"]) - windows.target_offset(d.action_space, d.action_target), 0)
    if rng is not None and d.repeat_frame_prob > 0:
      repeat = windows.repeat_draws(ep, n_windows, d.repeat_frame_prob, rng)
    if rng is not None and d.start_pose_noise > 0 and d.proprio == "relative":
      noise = windows.start_noise_draws(n_windows, d.start_pose_noise, rng)
    width = None
    if "masks" in ep:
      packed = packing.pack_masks(ep["masks"])
      ep["masks"], width = packed["bits"], packed["width"]
    w = windows.experiment_windows(ep, self.cfg, repeat=repeat, start_noise=noise)
    n = len(w["step"])
    self.counts.episode(reason, n, idle)
    w["instruction"] = language.pick_instructions(ep["instructions"], n, rng)
    w["file_path"] = np.full(n, ep["file_path"], object)
    if width is not None:
      w["mask_width"] = np.full(n, width, np.int32)
    return w


def pooled(
  stream: Iterator[tuple[rlds.Location, dict]],
  *,
  source: int,
  pool_windows: int,
  key: tuple[int, int, int] | None,
  skip: int = 0,
) -> Iterator[dict]:
  """One window at a time from pools of whole episodes (EpisodeStage outputs, in stream order).

  A pool takes episodes until it holds `pool_windows` windows or its epoch ends, then hands its
  windows out in the order seeded by (key, the pool's first Location), or in stream order with
  key=None. The first `skip` windows of the first pool are skipped (a resume).
  """
  stream = iter(stream)
  ahead = next(stream, None)
  while ahead is not None:
    start, members, n = ahead[0], [], 0
    while ahead is not None and (
      not members or (n < pool_windows and ahead[0].epoch == start.epoch)
    ):
      members.append(ahead[1])
      n += len(ahead[1]["step"])
      ahead = next(stream, None)
    after = ahead[0] if ahead is not None else None
    if not n:
      skip = 0
      continue
    pool = {k: np.concatenate([w[k] for w in members]) for k in members[0]}
    order = (
      np.arange(n)
      if key is None
      else randomness.generator(key[0], randomness.POOL, key[1], key[2], *start).permutation(n)
    )
    for offset in range(skip, n):
      window = {k: v[order[offset]] for k, v in pool.items()}
      yield {
        **window,
        "source": source,
        "pool": start,
        "offset": offset,
        "pool_size": n,
        "next": after,
      }
    skip = 0


class FrameStage:
  """Decodes, resizes and augments one window's frames (thread-safe; OpenCV releases the GIL)."""

  def __init__(self, cfg, augment: bool, summaries: list[summary.Summary], key: tuple[int, int]):
    self.cfg, self.augment, self.summaries, self.key = cfg, augment, summaries, key
    self.size = cfg.model.vision.image_size
    self._lock, self.windows_decoded = threading.Lock(), 0

  def __call__(self, w: dict) -> dict | None:
    d, size = self.cfg.data, self.size
    masks = packing.unpack_masks(w["masks"], w["mask_width"]) if "masks" in w else None
    if self.augment:  # one draw per window: every frame and mask gets the same view
      seed, host = self.key
      rng = randomness.generator(seed, randomness.FRAMES, host, w["index"])
      p = frames.sample_params(rng, d.crop_scale, d.rotation_deg, d.color_jitter)
    else:
      p = frames.eval_params(d.crop_scale)
    with self._lock:
      self.windows_decoded += 1
    try:
      image, masks = frames.transform(
        [frames.decode(j, size) for j in w["image"]], masks, size, p, **frames.geometry(d)
      )
    except ValueError:  # a corrupt frame loses its window, never the run; counted
      self.summaries[w["source"]].bad_frames()
      return None
    return {"image": image} if masks is None else {"image": image, "masks": masks}
