"""Evaluation with an injected delay: replies arrive d control steps late, the sim never waits."""

import numpy as np
import pytest

from controlvla_jax.sim import delayed


class FakeClient:
  """Query q answers targets whose x runs 0.001 * (100 q + i) (m); remembers the prefixes."""

  metadata = {"obs_horizon": 2, "action_horizon": 16, "action_space": "droid_7d"}

  def __init__(self):
    self.kwargs, self.seeds = [], []

  def infer(self, observation, seed=None, **prefix):
    self.kwargs.append(prefix)
    self.seeds.append(seed)
    q = len(self.kwargs) - 1
    a = np.zeros((16, 7), np.float32)
    a[:, 0] = 0.001 * (100 * q + np.arange(16))
    return {"actions": a, "targets": a}


def _frame():
  return {
    "image": np.zeros((4, 4, 3), np.uint8),
    "proprio": np.zeros(7, np.float32),
    "instruction": "go",
  }


def test_a_reply_arrives_after_exactly_delay_ticks_and_errors_come_with_it():
  ex = delayed.StepDelayExecutor(2)
  future = ex.submit(lambda x: x + 1, 1)
  ex.tick()
  assert not future.done()
  ex.tick()
  assert future.result() == 2
  assert delayed.StepDelayExecutor(0).submit(lambda: 5).result() == 5
  failing = ex.submit(lambda: 1 / 0)
  ex.tick()
  ex.tick()
  assert isinstance(failing.exception(), ZeroDivisionError)


def _episode(execution, delay, steps=40):
  broker = delayed.DelayedBroker(FakeClient(), execution, delay)
  broker.reset()
  actions = [broker.act(_frame()) for _ in range(steps)]
  broker.finish()
  return broker, np.stack(actions)


@pytest.mark.parametrize("execution", delayed.EXECUTIONS)
def test_each_trial_draws_its_own_noise_seeds(execution):
  client = FakeClient()
  broker = delayed.DelayedBroker(client, execution, 2, seed=3_000_000)
  per_trial = []
  for _ in range(2):
    broker.reset()
    for _ in range(20):
      broker.act(_frame())
    per_trial.append(list(client.seeds))
    client.seeds.clear()
  stride = delayed.TRIAL_NOISE_STRIDE
  assert per_trial[0] == [3_000_000 + k for k in range(len(per_trial[0]))]
  assert per_trial[1] == [3_000_000 + stride + k for k in range(len(per_trial[1]))]


def test_without_delay_sync_and_async_are_the_same_episode():
  (_, sync), (_, async_) = _episode("sync", 0), _episode("async", 0)
  np.testing.assert_array_equal(sync, async_)


def test_sync_holds_while_it_waits_and_async_keeps_moving():
  sync, a_sync = _episode("sync", 4)
  asyn, a_async = _episode("async", 4)
  # sync: 4 held steps before every chunk; async: only before the first.
  assert sync.trials[0].held_steps == 4 * 4 and asyn.trials[0].held_steps == 4
  # async moves every step after the first chunk, sync stands still 4 steps in 12.
  assert (np.diff(a_async[4:, 0]) != 0).all() and (np.diff(a_sync[4:, 0]) == 0).sum() >= 3 * 3
  # At a switch async jumps from chunk q position 11 to chunk q+1 position 4: 93 mm.
  assert asyn.trials[0].seam_jump_mm == pytest.approx(93.0, abs=1e-3)


def test_rtc_sends_the_running_chunk_with_the_delay_frozen():
  broker, _ = _episode("rtc", 3)
  client = broker.broker._client
  assert "action_prefix" not in client.kwargs[0]
  second = client.kwargs[1]  # sent at position 8 of chunk 0: its positions 8..15
  np.testing.assert_allclose(second["action_prefix"][:, 0], 0.001 * np.arange(8, 16), atol=1e-7)
  assert second["prefix_frozen"] == 3 and second["prefix_mode"] == "soft"


def test_delayed_rtc_evaluation_end_to_end(run_dir):
  res, stats = delayed.evaluate_delayed(
    str(run_dir), "reach-v3", 2, execution="rtc", delay_steps=2, max_steps=20, progress=False
  )
  assert len(res.trials) == len(stats) == 2
  for trial, s in zip(res.trials, stats, strict=True):
    assert s.held_steps >= 2  # the first chunk is 2 steps late
    assert trial.success or (s.seams >= 1 and s.seam_jump_mm is not None)
    assert np.isfinite(s.step_mm)


def test_the_delay_study_runs_the_training_time_rtc_mode(run_dir, rtc_run_dir):
  """A smoke test: one trial of rtc_train, served by the rtc-trained run, as trial lines."""
  from controlvla_jax.studies import delay_study

  out = rtc_run_dir / "delay.jsonl"
  with pytest.raises(ValueError, match="rtc_max_delay"):
    delay_study.run(str(run_dir), "reach-v3", out, modes=("rtc_train",))
  with pytest.raises(ValueError, match="need a policy trained with"):  # an ordinary run
    delay_study.run(str(run_dir), "reach-v3", out, modes=("rtc_train",), rtc_train_run=run_dir)
  with pytest.raises(ValueError, match="not trained with"):  # guidance on an rtc-trained run
    delay_study.run(str(rtc_run_dir), "reach-v3", out, modes=("rtc",))
  kw = dict(delays=(8,), seeds=(0,), trials=1, max_steps=24, rtc_train_run=str(rtc_run_dir))
  rows = delay_study.run(str(run_dir), "reach-v3", out, modes=("rtc_train",), **kw)
  (row,) = rows
  assert (row["study"], row["mode"], row["delay"], row["seed"], row["trial"]) == (
    "delay",
    "rtc_train",
    8,
    0,
    0,
  )
  assert row["run"] == str(rtc_run_dir) and row["held_steps"] >= 8
  assert row["success"] or (row["seams"] >= 1 and row["seam_jump_mm"] is not None)
  assert row["jerk"] is not None and row["jerk_achieved"] is not None
  assert delay_study.run(str(run_dir), "reach-v3", out, modes=("rtc_train",), **kw) == rows
