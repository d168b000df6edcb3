"""The action round trip: an expert demo, turned into training chunks, executed back as a policy's.

`ReplayClient` stands where the policy server stands. At every query it answers with the chunk
the training pipeline builds for that step of the recorded demo (`windows.make_windows`: the
action representation, its target pose and the padding at the episode's end), normalized and
unnormalized with the dataset's statistics, and composed into absolute targets with the pose the
robot sent (`actions.absolute_targets`, what the server does). The broker, the conversion to the
env's action and the env then run exactly as in `evaluate.run_trial`. A perfect policy can do no
better than this replay: where it fails, the action path loses what the demos hold.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from controlvla_jax.data import actions, normalize, windows
from controlvla_jax.sim import evaluate, expert


def demo_episode(demo: expert.Demo) -> dict:
  """A staged demo in the pipeline's internal episode layout (rlds.py), images left out."""
  obs = demo.observation
  return {
    "image": np.zeros(demo.length, object),
    "pose": obs["cartesian_position"],
    "target": demo.action[:, :6],
    "gripper": obs["gripper_position"],
    "action": demo.action,
  }


class ReplayClient:
  """A `PolicyClient` stand-in whose chunks come from one recorded demo (see module docstring).

  Args:
    demo: the recorded episode.
    env: the env being driven (its step counter says which window a query belongs to).
    stats: the normalization the trained policy would use (its clipping is part of the path).
    action_space, action_target, obs_horizon, action_horizon: as the training config's.
  """

  def __init__(
    self,
    demo: expert.Demo,
    env,
    stats: normalize.NormStats,
    *,
    action_space: str,
    action_target: str,
    obs_horizon: int = 2,
    action_horizon: int = 16,
  ):
    self.metadata = {
      "obs_horizon": obs_horizon,
      "action_horizon": action_horizon,
      "uses_object_branch": False,
      "action_space": action_space,
    }
    w = demo_windows(demo, action_space, action_target, obs_horizon, action_horizon)
    self._chunks = stats.unnormalize_actions(stats.normalize_actions(w["actions"]))
    self._env, self._space = env, action_space

  def infer(self, observation: dict, seed=None) -> dict:
    t = min(self._env.steps, len(self._chunks) - 1)  # past the demo's end: its last chunk
    chunk = self._chunks[t]
    return {
      "actions": chunk,
      "targets": actions.absolute_targets(observation["proprio"][-1], chunk, self._space),
    }


@dataclasses.dataclass(frozen=True)
class ReplayResult:
  task: str
  seed: int
  expert_success: bool
  replay_success: bool
  steps: int


def replay(
  env,
  demos: list[expert.Demo],
  *,
  action_space: str = "relative_10d",
  action_target: str = "commanded",
  offset: int = evaluate.OFFSET,
  count: int = evaluate.COUNT,
  obs_horizon: int = 2,
  action_horizon: int = 16,
  normalization: str = "minmax",
) -> list[ReplayResult]:
  """Replays every demo on its own layout; statistics are those of all the demos together."""
  from controlvla_client import ActionChunkBroker

  stats = demo_stats(demos, action_space, action_target, obs_horizon, action_horizon, normalization)
  out = []
  for demo in demos:
    client = ReplayClient(
      demo,
      env,
      stats,
      action_space=action_space,
      action_target=action_target,
      obs_horizon=obs_horizon,
      action_horizon=action_horizon,
    )
    broker = ActionChunkBroker(client, offset=offset, count=count)
    trial = evaluate.run_trial(
      env, broker, demo.seed, "wrist_image_left", action_space, with_masks=False
    )
    out.append(ReplayResult(demo.task, demo.seed, demo.success, trial.success, trial.steps))
  return out


def demo_windows(
  demo: expert.Demo, action_space: str, action_target: str, obs_horizon: int, action_horizon: int
) -> dict:
  """The training windows of one demo (data/windows.py), as the replay and its statistics see it."""
  return windows.make_windows(
    demo_episode(demo),
    obs_horizon=obs_horizon,
    action_horizon=action_horizon,
    action_space=action_space,
    action_target=action_target,
  )


def demo_stats(
  demos,
  action_space: str,
  action_target: str,
  obs_horizon: int,
  action_horizon: int,
  scheme: str = "minmax",
) -> normalize.NormStats:
  """The statistics `controlvla stats` computes, from the demos' windows."""
  acts, props = [], []
  for demo in demos:
    w = demo_windows(demo, action_space, action_target, obs_horizon, action_horizon)
    acts.append(w["actions"][~w["action_is_pad"]])
    props.append(w["proprio"].reshape(-1, w["proprio"].shape[-1]))  # all T_o frames, pooled
  return normalize.NormStats(
    normalize.Stats.from_samples(np.concatenate(acts)),
    normalize.Stats.from_samples(np.concatenate(props)),
    action_space,
    scheme,
  )
