"""Closed-loop evaluation through the real server and client reports exactly what Meta-World's own
success flag says, trial by trial."""

import numpy as np
import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.sim import env as env_lib, evaluate


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, fake_batches):
  from controlvla_jax.serving.policy import identity_norm_stats
  from controlvla_jax.training import trainer

  workdir = tmp_path_factory.mktemp("run")
  cfg = config_lib.get(
    "tiny",
    [
      f"train.workdir={workdir}",
      "train.steps=1",
      "data.batch_size=2",
      "train.checkpoint_every=1",
      "optim.warmup_steps=0",
    ],
  )
  trainer.train(
    cfg, "pretrain", batches=fake_batches(cfg), stats=identity_norm_stats(cfg.model), progress=False
  )
  return workdir


def test_two_trials_match_the_envs_own_success_flag(run_dir, monkeypatch):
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
  res = evaluate.evaluate(str(run_dir), "reach-v3", trials=2, max_steps=15, progress=False)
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


def test_parallel_workers_run_every_trial_on_its_own_layout(run_dir):
  res = evaluate.evaluate(
    str(run_dir), "reach-v3", trials=3, max_steps=4, progress=False, workers=2, seed=1
  )
  assert [t.seed for t in res.trials] == [evaluate.layout_seed(1, i) for i in range(3)]
  assert all(t.steps == 4 or t.success for t in res.trials)  # each ran to the cap or succeeded


def test_a_failing_worker_stops_the_evaluation_with_its_error(run_dir):
  with pytest.raises(RuntimeError, match="evaluation worker failed"):
    evaluate.evaluate(str(run_dir), "reach-v3", trials=2, camera="corner3", workers=2)


def test_wilson_interval_known_values():
  lo, hi = evaluate.wilson_interval(10, 20)
  np.testing.assert_allclose([lo, hi], [0.2993, 0.7007], atol=1e-3)
  assert evaluate.wilson_interval(0, 10)[0] == 0.0 and evaluate.wilson_interval(10, 10)[1] == 1.0
