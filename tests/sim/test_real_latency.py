"""Evaluation with the server's real latency: the simulation keeps a fixed control rate while the
request runs on a thread, and a reply is seen at the first step that begins after it arrived."""

import threading
import time

import numpy as np
import pytest

from controlvla_jax.sim import delayed
from controlvla_jax.studies import delay_study


class FakeClock:
  """Wall time that moves only when the test sets it or the executor sleeps."""

  def __init__(self):
    self.now, self.sleeps = 0.0, []

  def __call__(self) -> float:
    return self.now

  def sleep(self, seconds: float) -> None:
    self.sleeps.append(seconds)
    self.now += seconds


def _executor(rate_hz=10):
  clock = FakeClock()
  return delayed.RealLatencyExecutor(rate_hz, clock=clock, sleep=clock.sleep), clock


def test_a_reply_is_seen_at_the_first_step_that_begins_after_it_arrived():
  ex, clock = _executor()
  gate = threading.Event()
  ex.begin_step()  # step 0 starts the clock at t = 0
  future = ex.submit(lambda: gate.wait() and "chunk")
  clock.now = 0.03
  ex.begin_step()  # step 1: sleeps to t = 0.1; the reply is not in
  assert clock.sleeps == pytest.approx([0.07]) and not future.done()
  clock.now = 0.15  # the reply arrives during step 1 ...
  gate.set()
  ex.wait()
  assert not future.done()  # ... and is not seen before the next step begins
  clock.now = 0.18
  ex.begin_step()  # step 2, at t = 0.2
  assert future.result() == "chunk"
  fast = ex.submit(lambda: "at once")  # a reply in at once still waits for the next step
  ex.wait()
  assert not fast.done()
  ex.begin_step()
  assert fast.result() == "at once"
  m = ex.measured()
  assert m["delay_steps_measured"] == (2, 1)
  assert m["latency_ms"][0] == pytest.approx(150.0)  # sent at t = 0, arrived at t = 0.15
  assert (m["overruns"], m["overrun_ms"]) == (0, 0.0)


def test_a_late_step_is_counted_as_an_overrun_and_the_grid_restarts_from_it():
  ex, clock = _executor()
  ex.begin_step()
  clock.now = 0.25  # step 1 was due at t = 0.1
  ex.begin_step()
  assert clock.sleeps == []  # no sleep, and no pretending it began on time
  clock.now = 0.3
  ex.begin_step()  # due a period after the late step: t = 0.35
  assert clock.sleeps == pytest.approx([0.05])
  m = ex.measured()
  assert m["overruns"] == 1 and m["overrun_ms"] == pytest.approx(150.0)


def test_errors_come_with_the_reply_and_a_trial_starts_afresh():
  ex, clock = _executor()
  ex.begin_step()
  failing = ex.submit(lambda: 1 / 0)
  ex.wait()
  ex.begin_step()
  assert isinstance(failing.exception(), ZeroDivisionError)
  gate = threading.Event()
  stale = ex.submit(gate.wait)
  clock.now = 1.0
  ex.begin_step()  # 0.8 s late: an overrun
  assert ex.measured()["overruns"] == 1 and not stale.done()
  threading.Timer(0.05, gate.set).start()
  ex.start()  # waits for the request in flight and hands its reply over, unmeasured
  assert stale.done()
  assert ex.measured() == {
    "delay_steps_measured": (),
    "latency_ms": (),
    "overruns": 0,
    "overrun_ms": 0.0,
  }
  clock.now, clock.sleeps = 5.0, []
  ex.begin_step()  # the clock starts again at the new trial's first step
  assert clock.sleeps == [] and ex.measured()["overruns"] == 0
  with pytest.raises(ValueError, match="rate_hz"):
    delayed.RealLatencyExecutor(0)
  with pytest.raises(ValueError, match="not both or neither"):
    delayed.DelayedBroker(SlowClient(0), "async", 2, rate_hz=10)


class SlowClient:
  """Answers after `latency_s` of real time; query q's targets have x = 0.001 (100 q + i)."""

  metadata = {"obs_horizon": 2, "action_horizon": 16, "action_space": "droid_7d"}

  def __init__(self, latency_s):
    self.latency_s, self.queries = latency_s, 0

  def infer(self, observation, seed=None, **prefix):
    time.sleep(self.latency_s)
    a = np.zeros((16, 7), np.float32)
    a[:, 0] = 0.001 * (100 * self.queries + np.arange(16))
    self.queries += 1
    return {"actions": a, "targets": a}


def test_a_broker_on_real_threads_keeps_the_rate_and_measures_what_it_waited():
  """20 ms replies at 100 Hz: the loop never runs faster than the rate, and the delays the
  executor records are the ones the broker itself saw (and conditions rtc on)."""
  broker = delayed.DelayedBroker(SlowClient(0.02), "async", None, rate_hz=100)
  frame = {
    "image": np.zeros((4, 4, 3), np.uint8),
    "proprio": np.zeros(7, np.float32),
    "instruction": "go",
  }
  broker.reset()
  start = time.monotonic()
  for _ in range(40):
    broker.act(frame)
  elapsed = time.monotonic() - start
  broker.finish()
  broker.close()
  (stats,) = broker.trials
  measured = stats.delay_steps_measured
  assert elapsed >= 39 / 100
  assert measured and min(measured) >= 1
  assert list(broker.broker.delays) == list(measured[-len(broker.broker.delays) :])
  assert stats.held_steps >= measured[0]  # the first chunk: held until its reply was seen
  assert len(stats.latency_ms) == len(measured) and min(stats.latency_ms) >= 19.5
  assert stats.overruns >= 0 and stats.seams == len(measured) - 1
  assert "measured delay" in delayed.describe(broker.trials)
  assert delayed.stats_record(broker.trials)["delay_steps_measured"] == [list(measured)]


def _real_cell(mode, seed, success, delays):
  return [
    {
      "study": "delay",
      "mode": mode,
      "delay": "real",
      "rate_hz": 10.0,
      "seed": seed,
      "trial": i,
      "success": s,
      "steps": 50 if s else 200,
      "seam_jump_mm": 1.0 + i,
      "seams": 3,
      "jerk": 2.0,
      "jerk_achieved": 1.0,
      "step_mm": 2.0,
      "held_steps": 3,
      "delay_steps_measured": d,
      "overruns": 1,
    }
    for i, (s, d) in enumerate(zip(success, delays, strict=True))
  ]


def test_real_latency_cells_in_the_table_comparisons_and_figure(tmp_path):
  """A "real" delay sorts after the injected ones, shows its rate and measured delay, is a
  stratum of the comparisons, and is drawn at its mean measured delay."""
  rows = [
    *_real_cell("async", 0, [True, False], [[2, 3], [4]]),
    *_real_cell("rtc", 0, [True, True], [[2], [2, 2]]),
    {**_real_cell("async", 0, [True], [[1]])[0], "delay": 2, "delay_steps_measured": None},
  ]
  assert list(delay_study.cells(rows)) == [("async", 2), ("async", "real"), ("rtc", "real")]
  text = delay_study.table(rows)
  assert "| async | real, 10 Hz: 3.0 (max 4, 2 steps late) | 1/2 (50%) |" in text
  line = next(x for x in delay_study.comparisons(rows).splitlines() if x.startswith("| async"))
  assert "| 1 | 2/2 vs 1/2 |" in line  # the one stratum both ran: (real, seed 0)
  assert delay_study.plot(rows, tmp_path / "fig.png").stat().st_size > 1000
  assert delay_study.parse_delays("0,2,real") == (0, 2, "real")


def test_the_delay_study_runs_a_real_latency_cell_and_resumes_it(run_dir, tmp_path):
  """One async trial against the served tiny policy at 5 Hz: a trial line of the study's schema
  with delay "real", the rate and the measured delays; a second call finds the cell done, and a
  resume at another rate is refused."""
  out = tmp_path / "delay.jsonl"
  with pytest.raises(ValueError, match="control steps >= 0 or 'real'"):
    delay_study.run(str(run_dir), "reach-v3", out, modes=("async",), delays=("fast",))
  kw = dict(modes=("async",), delays=("real",), seeds=(0,), trials=1, max_steps=20, rate_hz=5)
  (row,) = delay_study.run(str(run_dir), "reach-v3", out, **kw)
  schema = ("study", "mode", "delay", "seed", "trial", "success", "steps", "seam_jump_mm", "jerk")
  assert set(schema) <= set(row)
  assert (row["study"], row["mode"], row["delay"], row["seed"], row["rate_hz"]) == (
    "delay",
    "async",
    "real",
    0,
    5,
  )
  measured = row["delay_steps_measured"]
  assert measured and min(measured) >= 1  # the first chunk came within the 4 s trial
  assert row["delay_max"] == max(measured) and row["delay_mean"] == pytest.approx(np.mean(measured))
  assert row["held_steps"] >= measured[0] and row["latency_ms_mean"] > 0
  assert isinstance(row["overruns"], int) and row["overrun_ms"] >= 0
  assert delay_study.run(str(run_dir), "reach-v3", out, **kw) == [row]
  with pytest.raises(ValueError, match="real-latency cells ran at"):
    delay_study.run(str(run_dir), "reach-v3", out, **{**kw, "rate_hz": 10})
