"""The two NumPy stages inside the tf.data graph: one call per episode, one call per window.

`EpisodeStage` checks, filters and windows a whole episode (calls are sequential, so its random
draws are reproducible); `FrameStage` decodes and augments one window's frames in parallel
workers (OpenCV releases the GIL). Both count what they skip in the dataset's Summary.
"""

from __future__ import annotations

import numpy as np

from controlvla_jax.data import actions, droid, frames, rlds, summary, windows

_IN = ("image", "pose", "target", "gripper", "action", "instructions", "file_path", "end")


class EpisodeStage:
  """One dataset's episodes (rlds.py's layout) -> their windows (see pipeline.window_dataset)."""

  def __init__(self, cfg, source: int, counts: summary.Summary, train: bool, seed: int):
    self.cfg, self.source, self.summary, self.train = cfg, source, counts, train
    self.rng = np.random.default_rng(seed)  # instruction choice and per-window augmentation seeds

  def __call__(self, image, pose, target, gripper, action, instructions, file_path, end,
               *masks) -> list:
    ep = {"image": image, "pose": pose, "target": target, "gripper": gripper, "action": action,
          "file_path": file_path.decode()}
    if masks:  # packed 8 pixels to a byte along W: an eighth of the bytes through the shuffle
      ep["masks"] = np.packbits(masks[0], axis=-1)
    if end:
      line = self.summary.end_pass()
      if self.summary.totals["windows"] == 0:  # else a training stream would spin forever
        raise ValueError(f"no usable windows: {line}")
      reason = "end"
    else:
      reason = droid.episode_problem(ep, self.cfg.data.success_only)
    if reason:
      ep = {k: v if k == "file_path" else v[:0] for k, v in ep.items()}
    m, d = self.cfg.model, self.cfg.data
    repeat = None
    if self.train and d.repeat_frame_prob > 0:
      n_windows = max(len(ep["pose"]) - windows.target_offset(d.action_space, d.action_target), 0)
      repeat = windows.repeat_draws(ep, n_windows, d.repeat_frame_prob, self.rng)
    w = windows.make_windows(ep, obs_horizon=m.obs_horizon, action_horizon=m.action_horizon,
                             action_space=self.cfg.data.action_space,
                             action_target=self.cfg.data.action_target,
                             proprio=self.cfg.data.proprio, frame_stride=self.cfg.data.frame_stride,
                             repeat=repeat)
    n = len(w["step"])
    if not end:
      self.summary.episode(reason, n)
    text = droid.pick_instruction(instructions, self.rng if self.train else None).encode()
    seeds = self.rng.integers(0, 2**63 - 1, size=n) if self.train else np.zeros(n, np.int64)
    out = [w["image"], w["proprio"], w["actions"], w["action_is_pad"], np.full(n, text, object),
           seeds.astype(np.int64), np.full(n, file_path, object), w["step"]]
    return out + ([w["masks"], np.full(n, masks[0].shape[-1], np.int32)] if masks else [])

  def tf_map(self, ep: dict) -> dict:
    """The tf.data map: episode dict -> dict of window tensors with a leading [W] axis."""
    tf = rlds.import_tf()
    m, d = self.cfg.model, actions.dims(self.cfg.data.action_space)
    dp = sum(actions.proprio_keys(self.cfg.data.proprio, self.cfg.data.action_space))
    spec = {"image": ([m.obs_horizon], tf.string), "proprio": ([m.obs_horizon, dp], tf.float32),
            "actions": ([m.action_horizon, d], tf.float32),
            "action_is_pad": ([m.action_horizon], tf.bool), "instruction": ([], tf.string),
            "seed": ([], tf.int64), "file_path": ([], tf.string), "step": ([], tf.int32)}
    inputs = [ep[k] for k in _IN]
    if "masks" in ep:
      spec["masks"] = ([m.obs_horizon, m.objects.num_objects, None, None], tf.uint8)
      spec["mask_width"] = ([], tf.int32)
      inputs.append(ep["masks"])
    outs = tf.numpy_function(self, inputs, [dtype for _, dtype in spec.values()])
    out = {k: tf.ensure_shape(x, [None, *shape]) for (k, (shape, _)), x in zip(spec.items(), outs, strict=True)}
    out["source"] = tf.fill(tf.shape(out["step"]), self.source)
    return out


class FrameStage:
  """One window's JPEG frames (and packed masks) -> uint8 [T_o, S, S, 3] (and [T_o, N, S, S])."""

  def __init__(self, cfg, augment: bool, summaries: list[summary.Summary]):
    self.cfg, self.augment, self.summaries = cfg, augment, summaries
    self.size = cfg.model.vision.image_size

  def __call__(self, jpegs, seed, source, *packed) -> list:
    d, size = self.cfg.data, self.size
    masks = np.unpackbits(packed[0], axis=-1, count=int(packed[1])) if packed else None
    if self.augment:  # one draw per window: every frame and mask gets the same view
      p = frames.sample_params(np.random.default_rng(seed), d.crop_scale, d.rotation_deg,
                               d.color_jitter)
    else:
      p = frames.eval_params(d.crop_scale)
    try:
      image, masks = frames.transform([frames.decode(j, size) for j in jpegs], masks, size, p)
      ok = True
    except ValueError:  # a corrupt frame loses its window, never the run; counted
      self.summaries[source].bad_frames()
      image = np.zeros((len(jpegs), size, size, 3), np.uint8)
      masks = None if masks is None else np.zeros((*masks.shape[:2], size, size), np.uint8)
      ok = False
    return [image, np.bool_(ok)] + ([] if masks is None else [masks])

  def tf_map(self, w: dict) -> dict:
    tf = rlds.import_tf()
    m, size = self.cfg.model, self.size
    inputs = [w["image"], w["seed"], w["source"]]
    if "masks" in w:
      inputs += [w["masks"], w["mask_width"]]
    outs = tf.numpy_function(self, inputs, [tf.uint8, tf.bool] + [tf.uint8] * ("masks" in w))
    out = {"image": tf.ensure_shape(outs[0], [m.obs_horizon, size, size, 3]), "ok": outs[1],
           **{k: w[k] for k in ("proprio", "actions", "action_is_pad", "instruction")}}
    if "masks" in w:
      out["masks"] = tf.ensure_shape(outs[2], [m.obs_horizon, m.objects.num_objects, size, size])
    return out

  def apply(self, ds, deterministic: bool):
    """Maps the stage over `ds` in parallel and drops the windows whose frames did not decode."""
    tf = rlds.import_tf()

    def decoded(w):
      return w["ok"]

    def without_flag(w):
      return {k: v for k, v in w.items() if k != "ok"}

    ds = ds.map(self.tf_map, num_parallel_calls=tf.data.AUTOTUNE, deterministic=deterministic)
    return ds.filter(decoded).map(without_flag)
