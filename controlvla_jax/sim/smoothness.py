"""Smoothness of an executed trajectory, next to success: what a robot would feel as jitter.

Per trial, from the end-effector position (xyz, m) at every control step:
  jerk           mean over steps of |x[k+3] - 3 x[k+2] + 3 x[k+1] - x[k]| (the third difference),
                 in mm per step^3, of the commanded targets (`jerk`) and of the positions the
                 arm reached (`jerk_achieved`: what the controller made of them)
  seam_jump_mm   mean over chunk switches of |first commanded xyz of the new chunk - the one
                 before it|, in mm (None without a switch)
  time_to_success  control steps until the env's success flag (None for a failed trial)

A chunk switch is a step whose action came from a newer chunk than the step before: read from
the broker's `seam_jumps` where it keeps them (AsyncChunkBroker, sim/delayed.py), else from its
`num_queries` (ActionChunkBroker queries and switches in the same step); a broker with neither
gives no seam figures. NumPy only.
"""

from __future__ import annotations

import numpy as np

FIELDS = ("jerk", "jerk_achieved", "seam_jump_mm", "seams", "time_to_success")


def jerk_mm(xyz_Tx3: np.ndarray) -> float | None:
  """Mean norm of the third difference of positions [T, 3] (m), in mm; None for T < 4."""
  x = np.asarray(xyz_Tx3, np.float64)
  if len(x) < 4:
    return None
  return 1e3 * float(np.linalg.norm(np.diff(x, n=3, axis=0), axis=1).mean())


def seam_jumps_mm(xyz_Tx3: np.ndarray, seam_steps) -> list[float]:
  """|x[s] - x[s - 1]| in mm at each seam step s >= 1."""
  x = np.asarray(xyz_Tx3, np.float64)
  return [1e3 * float(np.linalg.norm(x[s] - x[s - 1])) for s in seam_steps if 1 <= s < len(x)]


def _chunks(broker) -> int | None:
  """How many chunks the broker has switched to (a counter that grows by one per switch)."""
  if hasattr(broker, "seam_jumps"):
    return len(broker.seam_jumps)
  if hasattr(broker, "num_queries"):
    return int(broker.num_queries)
  return None


class Trace:
  """Records one trial: call `commanded(action)` after each `broker.act`, `achieved(obs)` after
  each env step, then `summary(success)`."""

  def __init__(self, broker):
    self.broker = broker
    self._commanded: list[np.ndarray] = []
    self._achieved: list[np.ndarray] = []
    self._seams: list[int] = []
    self._count = _chunks(broker)

  def commanded(self, action: np.ndarray) -> None:
    count = _chunks(self.broker)
    if count is not None and self._count is not None and count > self._count and self._commanded:
      self._seams.append(len(self._commanded))
    self._count = count
    self._commanded.append(np.asarray(action[:3], np.float64))

  def achieved(self, obs: dict) -> None:
    self._achieved.append(np.asarray(obs["cartesian_position"][:3], np.float64))

  def summary(self, success: bool) -> dict:
    """{field: value} for FIELDS (JSON-ready: floats, ints or None)."""
    seamed = self._count is not None
    jumps = seam_jumps_mm(np.array(self._commanded), self._seams) if seamed else []
    return {
      "jerk": jerk_mm(np.array(self._commanded)),
      "jerk_achieved": jerk_mm(np.array(self._achieved)),
      "seam_jump_mm": float(np.mean(jumps)) if jumps else None,
      "seams": len(jumps) if seamed else None,
      "time_to_success": len(self._commanded) if success else None,
    }
