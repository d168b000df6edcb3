"""Windows of one episode: T_o past frames and T_a future actions around each decision step t.

Index rules (T steps, T_o, T_a, stride s; o = 1 for relative_10d with observed targets, else 0):
  decision steps      t = 0 .. T-1-o (every step, at any stride)
  observation frames  max(t - s (T_o - 1 - i), 0), i = 0 .. T_o-1 (the first frame repeats at the
                      start)
  action k            source step j = t + s k, padded where j > T-1-o and then repeating the last
                      real action, so the loss can mask it (`action_is_pad`)
relative_10d's action k is a target pose seen from the pose at t, with the commanded gripper
position action[j, 6]. Which target, `action_target`:
  "commanded"  action_dict/cartesian_position[j], the pose the controller was sent at step j.
               A position controller lags its target (Meta-World's mocap weld, a real arm's
               impedance controller), so the pose reached at j + 1 falls short of it; policies
               that command reached poses undershoot, and the error compounds
               (docs/action_targets.md measures it).
  "observed"   cartesian_position[j + 1], the next observed pose (for datasets whose action_dict
               is zero-filled).
droid_7d's action k is DROID's raw action[j].
"""

from __future__ import annotations

import numpy as np

from controlvla_jax.config import ExperimentConfig
from controlvla_jax.data import actions

TARGETS = ("commanded", "observed")


def target_offset(action_space: str, action_target: str = "commanded") -> int:
  """1 where the last step has no target (observed next poses), else 0."""
  if action_target not in TARGETS:
    raise ValueError(f"unknown action_target {action_target!r}; expected one of {TARGETS}")
  return 1 if actions.dims(action_space) == 10 and action_target == "observed" else 0


def indices(T: int, obs_horizon: int, action_horizon: int, offset: int, stride: int = 1):
  """Index arrays of an episode's windows, frames and actions `stride` steps apart.

  Returns:
    t [W] decision steps, obs_idx [W, T_o], act_idx [W, T_a], act_pad bool [W, T_a];
    W = max(T - offset, 0).
  """
  if stride < 1:
    raise ValueError(f"frame_stride must be >= 1, got {stride}")
  t = np.arange(max(T - offset, 0))
  obs_idx = np.maximum(t[:, None] - stride * (obs_horizon - 1 - np.arange(obs_horizon)), 0)
  j = t[:, None] + stride * np.arange(action_horizon)
  last = T - 1 - offset
  return t, obs_idx, np.minimum(j, last), j > last


def make_windows(
  ep: dict,
  *,
  obs_horizon: int,
  action_horizon: int,
  action_space: str,
  action_target: str = "commanded",
  proprio: str = "absolute",
  frame_stride: int = 1,
  repeat: np.ndarray | None = None,
  start_pose: str = "episode",
  start_noise: np.ndarray | None = None,
) -> dict:
  """All windows of one episode in the model's representation (unnormalized, images encoded).

  Args:
    ep: the internal layout (rlds.py): pose [T, 6], target [T, 6] (for commanded targets),
      gripper [T, 1], action [T, 7], and when present image [T] bytes and masks [T, ...] (any
      per-step layout, e.g. packing.pack_masks).
    proprio: "absolute" or "relative" (actions.PROPRIO; the episode's first pose is the start).
    frame_stride: steps between consecutive frames and between consecutive actions (the
      released code sub-samples DROID's 15 Hz by 2, so a 16-action chunk spans ~2 s).
    repeat: bool [W] or None: windows whose history frames are all replaced by the current frame
      (image, proprio and each object's own mask alike; see `repeat_draws`).
    start_pose: the relative proprio's start: "episode" (the episode's first pose) or "window"
      (each window's first frame, after `repeat`), as data.start_pose.
    start_noise: float [W, 6] or None: added to each window's start pose, position and
      axis-angle (`start_noise_draws`; the released N(0, 0.05) on all six components).
  Returns:
    proprio f32 [W, T_o, D], actions f32 [W, T_a, D], action_is_pad bool [W, T_a], step int32
    [W], and image [W, T_o] bytes and masks [W, T_o, ...] where the episode has them.
  """
  T = len(ep["pose"])
  offset = target_offset(action_space, action_target)
  t, obs_idx, act_idx, pad = indices(T, obs_horizon, action_horizon, offset, frame_stride)
  if repeat is not None and len(t):
    obs_idx = np.where(np.asarray(repeat)[:, None], t[:, None], obs_idx)
  absolute = actions.proprio(ep["pose"], ep["gripper"], action_space)
  start = None
  if T:
    start = absolute[obs_idx[:, 0]] if start_pose == "window" else absolute[:1]
    if start_noise is not None:
      start = perturbed_start(np.broadcast_to(start, (len(t), start.shape[-1])), start_noise)
    start = start if start_pose == "window" or start_noise is not None else start[0]  # [W|1, D]
  frames = (
    actions.model_proprio(absolute[obs_idx], start, proprio)
    if T
    else np.zeros((0, obs_horizon, sum(actions.proprio_keys(proprio, action_space))))
  )
  if actions.dims(action_space) == 7:
    chunk = ep["action"][act_idx]
  else:
    goal = target_poses(ep, action_target)
    chunk = actions.relative_10d(
      ep["pose"][t][:, None], goal[act_idx + offset], ep["action"][act_idx, 6:7]
    )
  out = {
    "proprio": frames.astype(np.float32),
    "actions": chunk.astype(np.float32),
    "action_is_pad": pad,
    "step": t.astype(np.int32),
  }
  for key in ("image", "masks"):  # absent when not read (the statistics read no image)
    if key in ep:
      out[key] = ep[key][obs_idx]
  return out


def perturbed_start(start_Wx10: np.ndarray, noise_Wx6: np.ndarray) -> np.ndarray:
  """[W, 10] absolute start poses (xyz, rot6d, gripper) + noise on the position and on the
  rotation's axis-angle vector, as the released datasets perturb [pos, rotvec] (a pose in
  axis-angle + N(0, s) per component, then back to a matrix)."""
  s = np.array(start_Wx10, np.float64)
  n = np.asarray(noise_Wx6, np.float64)
  rotvec = actions.matrix_to_rotvec(actions.rot6d_to_matrix(s[:, 3:9])) + n[:, 3:]
  s[:, :3] += n[:, :3]
  s[:, 3:9] = actions.matrix_to_rot6d(actions.rotvec_to_matrix(rotvec))
  return s


def start_noise_draws(num_windows: int, std: float, rng: np.random.Generator) -> np.ndarray:
  """float [num_windows, 6] ~ N(0, std): one start-pose perturbation per window."""
  return rng.normal(0.0, std, (num_windows, 6))


def target_poses(ep: dict, action_target: str) -> np.ndarray:
  """[T, 6] poses whose step-j entry (observed: j + 1) is action j's target."""
  if action_target == "observed":
    return ep["pose"]
  target = ep.get("target")
  if target is None or (len(target) and not np.any(target)):
    raise ValueError(
      "data.action_target='commanded' needs action_dict/cartesian_position, which "
      "this episode lacks (or holds only zeros): set data.action_target=observed"
    )
  return target


def repeat_draws(ep: dict, num_windows: int, prob: float, rng: np.random.Generator) -> np.ndarray:
  """Repeat-frame augmentation (released, p = 0.5): before the first grasp (the first step whose
  gripper command, action[:, 6], exceeds 0.5), each window repeats its current frame with
  probability `prob`, so the policy does not lean on a history that a static start lacks.
  -> bool [num_windows]."""
  closing = np.flatnonzero(np.asarray(ep["action"])[:, 6] > 0.5)
  first_grasp = closing[0] if len(closing) else len(ep["action"])
  draws = rng.random(num_windows) < prob
  return draws & (np.arange(num_windows) < first_grasp)


def experiment_windows(
  ep: dict,
  cfg: ExperimentConfig,
  *,
  repeat: np.ndarray | None = None,
  start_noise: np.ndarray | None = None,
) -> dict:
  """`make_windows` with an experiment's settings: the model's horizons and the data's action
  space, target, proprio, frame stride and start pose. What the streaming pipeline
  (data/stages.py) and the held set (data/memory.py) both cut, so the two cannot drift."""
  d, m = cfg.data, cfg.model
  return make_windows(
    ep,
    obs_horizon=m.obs_horizon,
    action_horizon=m.action_horizon,
    action_space=d.action_space,
    action_target=d.action_target,
    proprio=d.proprio,
    frame_stride=d.frame_stride,
    repeat=repeat,
    start_pose=d.start_pose,
    start_noise=start_noise,
  )
