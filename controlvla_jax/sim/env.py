"""A Meta-World v3 task with DROID-schema observations, object masks and absolute-target actions.

Layouts are reproducible: `reset(seed)` draws the object and goal positions from `seed` alone
(Meta-World's own `reset(seed=)` does not), so an episode is replayed from its seed and actions.

Observations (dict, DROID keys): `wrist_image_left` uint8 [S, S, 3] from the gripperPOV camera;
`exterior_image_1_left` uint8 [S, S, 3] from a third-person camera (upright); `cartesian_position`
float64 [6] (hand xyz, tool-frame extrinsic XYZ angles, see `pose.py`); `gripper_position`
float64 [1] (0 open, 1 closed); `joint_position` float64 [7]; `object_masks` uint8 [N, S, S] from
the `camera` view (`mask_image_key` names that image).

Actions: Meta-World moves the hand's mocap target by delta * action_scale (0.01 m) per step,
delta in [-1, 1]^3, plus a gripper effort; the hand follows the mocap through a weld, a few
millimetres behind. The DROID-style action is 7-D: an absolute target [x, y, z, roll, pitch, yaw]
and the gripper command in [0, 1]. The target position is that new mocap position (clipped to
Meta-World's mocap bounds), so `step_target` holds the hand at a target, as a position
controller does (a delta from the lagging hand would overshoot and oscillate), and replaying
recorded targets reproduces a demo exactly. Meta-World fixes the hand orientation, so the target
angles are recorded as that fixed orientation and ignored by `step_target`.
"""

from __future__ import annotations

import functools
import os
import threading
import typing
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import metaworld  # noqa: E402
import numpy as np  # noqa: E402
from metaworld import policies  # noqa: E402

from controlvla_jax.sim import (
  appearance as appearance_lib,  # noqa: E402
  camera as camera_lib,  # noqa: E402
  masks as sim_masks,  # noqa: E402
  perturb as perturb_lib,  # noqa: E402
  pose,  # noqa: E402
  tasks as task_lib,  # noqa: E402
)

ARM_JOINTS = tuple(f"right_j{i}" for i in range(7))


class StepResult(typing.NamedTuple):
  obs: dict[str, np.ndarray]  # the observation after the step
  reward: float
  success: bool  # Meta-World's own success flag for the new state
  truncated: bool  # the episode reached max_steps


_MT1_LOCK = threading.Lock()


@functools.cache
def _benchmark(task: str):
  """Meta-World's MT1 benchmark of `task`, built once per process. Building it seeds and draws
  from NumPy's process-wide random state (50 goal resets), so two threads building it at once
  (the parallel evaluation's workers) interleave their draws and Meta-World's own check that the
  50 goals differ can fail: the lock makes the construction one thread at a time."""
  with _MT1_LOCK:
    return metaworld.MT1(task, seed=0)


def _make_env(task: str):
  """One goal-observable environment (the scripted experts read the goal from the state)."""
  benchmark = _benchmark(task)
  env = benchmark.train_classes[task]()
  env.set_task(benchmark.train_tasks[0])
  env.reset()
  return env


class MetaWorldEnv:
  """One Meta-World task (see the module docstring).

  Args:
    task: a Meta-World v3 name, e.g. "pick-place-v3".
    camera: the policy's camera; masks are rendered from it. "gripperPOV" fills
      `wrist_image_left`; any other camera fills `exterior_image_1_left` instead of
      `exterior_camera`.
    image_size: S, the side of every image and mask.
    seed: the layout seed of the first `reset()` without a seed; later ones count up from it.
    object_bodies: mask objects (bodies or sites); None takes the task registry's.
    exterior_camera: the third-person camera when `camera` is the wrist camera.
    max_steps: episode length limit; None is Meta-World's (500).
    render: the observation's images and masks, a subset of RENDERED; an image left out is not
      rendered (rendering is most of a step's cost) and is absent from the observation.
    perturbation: an appearance change of `sim/perturb.py` (e.g. "object_color") or a graded
      test condition of `sim/appearance.py` (e.g. "object_hue_90"), applied once to the model
      and kept over resets; None is the unperturbed scene. Masks and physics are unaffected.
  """

  RENDERED = ("wrist_image_left", "exterior_image_1_left", "object_masks")

  def __init__(
    self,
    task: str,
    camera: str = camera_lib.WRIST_CAMERA,
    image_size: int = 64,
    seed: int = 0,
    object_bodies: typing.Sequence[str] | None = None,
    exterior_camera: str = camera_lib.DEFAULT_EXTERIOR,
    max_steps: int | None = None,
    render: typing.Sequence[str] = RENDERED,
    perturbation: str | None = None,
  ):
    graded = perturbation in appearance_lib.CONDITIONS
    perturb_lib.check(None if graded else perturbation)
    unknown = set(render) - set(self.RENDERED)
    if unknown:
      raise ValueError(f"cannot render {sorted(unknown)}; choose from {self.RENDERED}")
    self.render = tuple(render)
    self.spec = task_lib.get(task)
    self.object_names = tuple(self.spec.objects if object_bodies is None else object_bodies)
    self._env = _make_env(task)
    self.model, self.data = self._env.model, self._env.data
    self.perturbation = perturbation
    perturb_lib.apply(self.model, task, None if graded else perturbation)
    painted = perturbation is None or graded
    self.painter = appearance_lib.Painter(self.model, task) if painted else None
    self.appearance = appearance_lib.CANONICAL
    self.cameras = camera_lib.Cameras(self.model, image_size)
    wrist = camera == camera_lib.WRIST_CAMERA
    self.exterior_camera = exterior_camera if wrist else camera
    for name in (camera, self.exterior_camera):
      self.cameras.check(name)
    self.mask_image_key = "wrist_image_left" if wrist else "exterior_image_1_left"
    self.masks = sim_masks.SimMaskProvider(self.model, self.data, self.cameras, camera)
    self.masks.start(None, self.object_names)
    if graded:
      self.set_appearance(appearance_lib.condition(perturbation, len(self.spec.objects)))
    self.action_scale = float(self._env.action_scale)
    # Meta-World refuses to step past its own max_path_length (500): that caps every limit.
    self.max_steps = min(int(max_steps or self._env.max_path_length), self._env.max_path_length)
    self._expert = policies.ENV_POLICY_MAP[task]()
    self._qpos = np.array([self.model.joint(j).qposadr[0] for j in ARM_JOINTS])
    self._next_seed, self.episode_seed, self.steps = seed, None, 0
    self._state = None

  @property
  def state(self) -> np.ndarray:
    """A copy of Meta-World's state vector float [39] (hand xyz, gripper, then the objects' poses,
    e.g. the first object's xyz at [4:7]): for analysis scripts; the policy never sees it."""
    if self._state is None:
      raise RuntimeError("call reset() first")
    return np.array(self._state, np.float64)

  @property
  def instruction(self) -> str:
    return self.spec.instruction

  def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
    """Starts an episode whose layout depends on `seed` only; returns the first observation."""
    seed = self._next_seed if seed is None else int(seed)
    self._next_seed = seed + 1
    u = self._env
    u._freeze_rand_vec = False
    u.seeded_rand_vec = True
    u.seed(seed)
    self._state, _ = u.reset()
    self.episode_seed, self.steps = seed, 0
    return self.observe()

  def set_appearance(self, appearance: appearance_lib.Appearance) -> None:
    """How the scene looks from now on (sim/appearance.py: a corpus draw, a graded test
    condition or CANONICAL); physics and masks stay the canonical scene's. Not combined with a
    `perturbation`."""
    if self.painter is None:
      raise ValueError("set_appearance is not combined with a perturbation")
    if self.painter.apply(appearance):
      self.cameras.reload()
    self.appearance = appearance

  def observe(self) -> dict[str, np.ndarray]:
    """The observation of the current state (see the module docstring)."""
    hand = self.data.body("hand")
    fingers = self.data.body("rightclaw").xpos - self.data.body("leftclaw").xpos
    obs = {
      "cartesian_position": pose.tool_pose(hand.xpos, hand.xmat),
      "gripper_position": np.array([pose.gripper_closedness(np.linalg.norm(fingers))]),
      "joint_position": self.data.qpos[self._qpos].astype(np.float64),
    }
    cameras = {
      "wrist_image_left": camera_lib.WRIST_CAMERA,
      "exterior_image_1_left": self.exterior_camera,
    }
    for key, name in cameras.items():
      if key in self.render:
        obs[key] = self.cameras.rgb(self.data, name)
    if "object_masks" in self.render:
      obs["object_masks"] = self.masks.track(obs.get(self.mask_image_key))
    return obs

  def step(self, action: np.ndarray) -> StepResult:
    """Steps with Meta-World's own action: float [4] (dx, dy, dz, gripper effort) in [-1, 1]."""
    if self._state is None:
      raise RuntimeError("call reset() first")
    if self.steps >= self.max_steps:
      raise RuntimeError(f"the episode already ran {self.max_steps} steps; call reset()")
    action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    self._state, reward, _, _, info = self._env.step(action)
    self.steps += 1
    return StepResult(
      self.observe(), float(reward), bool(info["success"]), self.steps >= self.max_steps
    )

  def step_target(self, target: np.ndarray) -> StepResult:
    """Steps towards a DROID-style absolute target float [7] (orientation ignored)."""
    return self.step(self.delta_from_target(target))

  def delta_from_target(self, target: np.ndarray) -> np.ndarray:
    """Meta-World's action float [4] that moves the mocap towards `target` float [7], clipped."""
    target = np.asarray(target, np.float64)
    delta = (target[:3] - self.data.mocap_pos[0]) / self.action_scale
    effort = pose.gripper_effort(target[6])
    return np.clip(np.append(delta, effort), -1.0, 1.0)

  def target_from_delta(self, action: np.ndarray) -> np.ndarray:
    """The DROID-style absolute target float [7] of Meta-World's action float [4]."""
    action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    position = np.clip(
      self.data.mocap_pos[0] + action[:3] * self.action_scale,
      self._env.mocap_low,
      self._env.mocap_high,
    )
    return np.concatenate([position, pose.NEUTRAL_EULER, [pose.gripper_command(action[3])]])

  def expert_action(self) -> np.ndarray:
    """The scripted expert's action float [4] for the current state, clipped to [-1, 1]."""
    if self._state is None:
      raise RuntimeError("call reset() first")
    with warnings.catch_warnings():  # the experts' gains overshoot on purpose; we clip as the env
      warnings.simplefilter("ignore", UserWarning)
      action = self._expert.get_action(self._state)
    return np.clip(np.asarray(action, np.float64), -1.0, 1.0)

  def close(self) -> None:
    self.cameras.close()
    self._env.close()

  def __enter__(self) -> MetaWorldEnv:
    return self

  def __exit__(self, *exc) -> None:
    self.close()
