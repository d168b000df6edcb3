"""Closed-loop evaluation through the real server and client reports exactly what Meta-World's own
success flag says, trial by trial."""

import numpy as np
import pytest

from controlvla_jax.sim import env as env_lib, evaluate


@pytest.fixture(scope="module")
def served(run_dir):
  """One server of the run's policy for the module's evaluations: each is a client of its own."""
  with evaluate.ServedRun(str(run_dir)) as url:
    yield url


def test_two_trials_match_the_envs_own_success_flag(run_dir, served, monkeypatch):
  flags: list[list[bool]] = []
  make = env_lib._make_env

  def spying_make(task):
    env = make(task)
    reset, step = env.reset, env.step

    def spy_reset(*a, **k):
      flags.append([])
      return reset(*a, **k)

    def spy_step(action):
      obs, reward, term, trunc, info = step(action)
      if len(flags) == 2 and len(flags[-1]) == 6:  # the second trial: Meta-World says success
        info = {**info, "success": 1.0}
      flags[-1].append(bool(info["success"]))
      return obs, reward, term, trunc, info

    env.reset, env.step = spy_reset, spy_step
    return env

  monkeypatch.setattr(env_lib, "_make_env", spying_make)
  res = evaluate.evaluate(
    str(run_dir), "reach-v3", trials=2, max_steps=15, progress=False, url=served
  )
  episodes = flags[-2:]  # the constructor's own reset comes first
  assert len(res.trials) == 2
  for trial, seen in zip(res.trials, episodes, strict=True):
    assert trial.success == any(seen)
    assert trial.steps == len(seen)
    assert trial.seed >= evaluate.EVAL_SEED_OFFSET  # held out from every demo layout
  assert res.trials[1].success and res.trials[1].steps == 7  # stops at the success
  assert res.successes == sum(any(f) for f in episodes)
  lo, hi = res.interval
  assert 0.0 <= lo <= res.rate <= hi <= 1.0


def test_parallel_workers_run_every_trial_on_its_own_layout(run_dir, served):
  res = evaluate.evaluate(
    str(run_dir), "reach-v3", trials=3, max_steps=4, progress=False, workers=2, seed=1, url=served
  )
  assert [t.seed for t in res.trials] == [evaluate.layout_seed(1, i) for i in range(3)]
  assert all(t.steps == 4 or t.success for t in res.trials)  # each ran to the cap or succeeded


def test_a_failing_worker_stops_the_evaluation_with_its_error(run_dir, served):
  with pytest.raises(RuntimeError, match="evaluation worker failed"):
    evaluate.evaluate(str(run_dir), "reach-v3", trials=2, camera="corner3", workers=2, url=served)


def test_wilson_interval_known_values():
  lo, hi = evaluate.wilson_interval(10, 20)
  np.testing.assert_allclose([lo, hi], [0.2993, 0.7007], atol=1e-3)
  assert evaluate.wilson_interval(0, 10)[0] == 0.0 and evaluate.wilson_interval(10, 10)[1] == 1.0


class _ImageSteeredClient:
  """A policy whose targets depend on the images and masks it is sent (droid_7d targets: the
  latest pose moved by an amount read from the frames), so a trial diverges if a frame changes."""

  metadata = {"obs_horizon": 2, "action_horizon": 16, "uses_object_branch": True}

  def __init__(self):
    self.sent = []

  def infer(self, observation, seed=None):
    self.sent.append(observation)
    pose = np.asarray(observation["proprio"][-1], np.float64)
    steer = observation["image"].mean((0, 1, 2)) / 255.0 - 0.4  # [3]
    steer[2] += observation["object_masks"].mean() - 0.05
    targets = np.repeat(pose[None], 16, 0)
    targets[:, :3] += 0.01 * np.arange(1, 17)[:, None] * steer
    targets[:, 6] = float(len(self.sent) % 3 == 0)
    return {"actions": targets.astype(np.float32)}


class _EveryFrameBroker:
  """The same broker without `reads_frame`: run_trial then renders every step."""

  def __init__(self, broker):
    self._broker = broker

  def reset(self):
    self._broker.reset()

  def act(self, frame):
    return self._broker.act(frame)


def test_rendering_only_the_frames_the_broker_sends_gives_the_same_trial(monkeypatch):
  from controlvla_client import ActionChunkBroker

  rendered = []
  with env_lib.MetaWorldEnv(
    "pick-place-v3", image_size=32, max_steps=40, render=("wrist_image_left", "object_masks")
  ) as env:
    rgb, seg = env.cameras.rgb, env.cameras.segmentation
    monkeypatch.setattr(env.cameras, "rgb", lambda *a: rendered.append("rgb") or rgb(*a))
    monkeypatch.setattr(env.cameras, "segmentation", lambda *a: rendered.append("seg") or seg(*a))
    runs = {}
    for name in ("every", "sparse"):
      client = _ImageSteeredClient()
      broker = ActionChunkBroker(client, offset=0, count=8)
      broker = _EveryFrameBroker(broker) if name == "every" else broker
      rendered.clear()
      trial = evaluate.run_trial(env, broker, 1_000_003, "wrist_image_left", "droid_7d", True)
      runs[name] = (trial, client.sent, rendered.count("rgb"), rendered.count("seg"))
      assert env.render == ("wrist_image_left", "object_masks")  # restored after the trial
  (t_every, sent_every, rgb_every, seg_every), (t_sparse, sent_sparse, rgb_sparse, seg_sparse) = (
    runs["every"],
    runs["sparse"],
  )
  assert (t_every.steps, t_every.success) == (t_sparse.steps, t_sparse.success)
  assert len(sent_every) == len(sent_sparse) == 5  # 40 steps, a query every 8
  for a, b in zip(sent_every, sent_sparse, strict=True):
    assert a.keys() == b.keys()
    for key in ("image", "proprio", "object_masks"):
      np.testing.assert_array_equal(a[key], b[key])
  assert rgb_every == seg_every == 41  # the reset's observation and one per step
  # The observations of steps 0, 7, 8, 15, 16, ..., 39, 40: the last two for a query never made.
  assert rgb_sparse == seg_sparse == 11


@pytest.fixture
def targets(monkeypatch) -> list[np.ndarray]:
  """Every target the env is stepped with, in order (MetaWorldEnv.step_target spied on)."""
  seen: list[np.ndarray] = []
  step_target = env_lib.MetaWorldEnv.step_target

  def spy(self, target):
    seen.append(np.asarray(target).copy())
    return step_target(self, target)

  monkeypatch.setattr(env_lib.MetaWorldEnv, "step_target", spy)
  return seen


def test_seeded_noise_replays_a_trial_exactly_and_unseeded_does_not(run_dir, served, targets):
  runs = []
  for seed_noise in (True, True, False, False):  # one server for the four evaluations
    targets.clear()
    res = evaluate.evaluate(
      str(run_dir),
      "reach-v3",
      trials=2,
      max_steps=9,
      progress=False,
      seed_noise=seed_noise,
      url=served,
    )
    runs.append((np.stack(targets), [t.noise_seed for t in res.trials]))
  assert runs[0][1] == [evaluate.noise_seed(evaluate.layout_seed(0, i)) for i in range(2)]
  np.testing.assert_array_equal(runs[0][0], runs[1][0])  # the same noise, the same rollout
  assert runs[2][1] == [None, None]
  assert not np.array_equal(runs[2][0], runs[3][0])  # the server draws fresh noise per request


def test_eval_layout_replays_one_trial_of_a_larger_evaluation(run_dir, served, targets, tmp_path):
  import json

  from controlvla_jax import cli

  res = evaluate.evaluate(
    str(run_dir), "reach-v3", trials=3, max_steps=9, progress=False, seed=2, url=served
  )
  assert [t.steps for t in res.trials] == [9, 9, 9]
  third = np.stack(targets[18:27])
  targets.clear()
  out = tmp_path / "replay.jsonl"
  layout = str(res.trials[2].seed)
  argv = ["eval", "--run", str(run_dir), "--task", "reach-v3", "--layout", layout]
  assert cli.main(argv + ["--max-steps", "9", "--out", str(out)]) == 0
  np.testing.assert_array_equal(np.stack(targets), third)  # the same rollout, step for step
  row = json.loads(out.read_text())
  assert row["seeds"] == [res.trials[2].seed] and row["noise_seeds"] == [res.trials[2].noise_seed]
  assert cli.main(argv + ["--delay-steps", "2"]) != 0  # a clear error: replays are undelayed
