"""Smoothness figures of a trajectory: jerk, seam jumps, time to success (NumPy only)."""

import numpy as np
import pytest

from controlvla_jax.sim import smoothness


def test_jerk_is_the_third_difference_in_mm():
  k = np.arange(10, dtype=np.float64)[:, None]
  assert smoothness.jerk_mm(0.01 * k * np.ones(3)) == pytest.approx(0.0, abs=1e-9)  # constant speed
  assert smoothness.jerk_mm(0.002 * k**2 * np.ones(3)) == pytest.approx(0.0, abs=1e-9)
  cubic = np.concatenate([1e-3 * k**3, np.zeros((10, 2))], axis=1)  # third difference 6e-3 m
  assert smoothness.jerk_mm(cubic) == pytest.approx(6.0)
  assert smoothness.jerk_mm(cubic[:3]) is None


class _Broker:
  """Queries at steps 0, 4, 8 (ActionChunkBroker-like); each chunk jumps x by 10 mm."""

  def __init__(self):
    self.num_queries, self.step = 0, 0

  def act(self):
    if self.step % 4 == 0:
      self.num_queries += 1
    self.step += 1
    return np.array([0.001 * self.step + 0.01 * (self.num_queries - 1), 0.0, 0.0])


def test_a_trace_finds_the_chunk_switches_and_times_success():
  broker = _Broker()
  trace = smoothness.Trace(broker)
  for _ in range(10):
    action = broker.act()
    trace.commanded(action)
    trace.achieved({"cartesian_position": np.concatenate([0.5 * action, np.zeros(3)])})
  won, lost = trace.summary(True), trace.summary(False)
  assert won["seams"] == 2 and won["seam_jump_mm"] == pytest.approx(11.0)  # 1 mm step + 10 mm
  assert won["time_to_success"] == 10 and lost["time_to_success"] is None
  assert won["jerk"] > 0 and won["jerk_achieved"] == pytest.approx(won["jerk"] / 2)
  assert set(won) == set(smoothness.FIELDS)
  no_counter = smoothness.Trace(object())
  no_counter.commanded(np.zeros(3))
  assert no_counter.summary(False)["seams"] is None
