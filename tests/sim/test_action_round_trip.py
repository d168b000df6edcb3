"""The action round trip: expert demos, turned into the training representation (commanded
targets, relative_10d, the normalizer) and executed back through the evaluation's path (the
broker's chunk offsets, the server's composition with the query pose, the conversion to
Meta-World's action and gripper), succeed as often as the expert did, within one trial.

Rendering is off (`render=()`): the action path does not depend on pixels, and physics alone runs
at about a millisecond a step.
"""

import pytest

from controlvla_jax.sim import env as env_lib, expert, replay

TASKS = ("pick-place-v3", "hand-insert-v3", "drawer-open-v3")
DEMOS = 4


@pytest.mark.parametrize("task", TASKS)
def test_action_round_trip_replays_expert_demos_as_well_as_the_expert(task):
  with env_lib.MetaWorldEnv(task, render=(), max_steps=300) as env:
    demos = [expert.run_expert(env, seed) for seed in range(DEMOS)]
    results = replay.replay(env, demos)
  expert_successes = sum(r.expert_success for r in results)
  replayed = sum(r.replay_success for r in results)
  assert expert_successes >= DEMOS - 1  # the scripted experts solve these tasks
  assert replayed >= expert_successes - 1, [
    (r.seed, r.expert_success, r.replay_success) for r in results
  ]


def test_action_round_trip_fails_with_the_old_path():
  """The check can fail: observed next poses as targets (the lagging pose, not the command),
  executed 3 actions late, lose most of the demos on the same layouts."""
  with env_lib.MetaWorldEnv("pick-place-v3", render=(), max_steps=300) as env:
    demos = [expert.run_expert(env, seed) for seed in range(DEMOS)]
    good = replay.replay(env, demos)
    old = replay.replay(env, demos, action_target="observed", offset=3, count=5)
  assert sum(r.replay_success for r in old) < sum(r.replay_success for r in good)
