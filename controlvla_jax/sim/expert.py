"""One scripted-expert demonstration, recorded step by step in DROID's episode layout.

Step t holds the observation the expert acted on and the action it chose there, as RLDS does:
`action[t]` is the absolute 7-D target of the delta taken from `observation[t]`, and `reward[t]`
is the reward of that step. The episode ends `extra_steps` steps after the first success (so the
demo shows the task finished and the object let go of, where the expert does), or at max_steps.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from controlvla_jax.sim import env as env_lib

OBSERVATION_KEYS = (
  "wrist_image_left",
  "exterior_image_1_left",
  "cartesian_position",
  "gripper_position",
  "joint_position",
  "object_masks",
)


@dataclasses.dataclass
class Demo:
  """A recorded episode: arrays with a leading T axis, plus what is needed to replay it."""

  task: str
  seed: int
  success: bool
  observation: dict[str, np.ndarray]  # OBSERVATION_KEYS -> [T, ...]
  action: np.ndarray  # float64 [T, 7]: absolute target xyz, angles, gripper command
  delta: np.ndarray  # float64 [T, 4]: Meta-World's action as the expert commanded it (clipped)
  reward: np.ndarray  # float32 [T]

  @property
  def length(self) -> int:
    return int(self.action.shape[0])


def run_expert(env: env_lib.MetaWorldEnv, seed: int, extra_steps: int = 5) -> Demo:
  """Records one expert episode on the layout of `seed`."""
  obs = env.reset(seed)
  frames, actions, deltas, rewards = [], [], [], []
  success, left = False, extra_steps
  while True:
    delta = env.expert_action()
    frames.append(obs)
    actions.append(env.target_from_delta(delta))
    deltas.append(delta)
    result = env.step(delta)
    obs = result.obs
    rewards.append(result.reward)
    success = success or result.success
    if success:
      left -= 1
    if (success and left < 0) or result.truncated:
      break
  # An env that renders nothing (env.render) records the low-dimensional keys only.
  observation = {k: np.stack([f[k] for f in frames]) for k in OBSERVATION_KEYS if k in obs}
  return Demo(
    env.spec.name,
    seed,
    success,
    observation,
    np.stack(actions),
    np.stack(deltas),
    np.asarray(rewards, np.float32),
  )
