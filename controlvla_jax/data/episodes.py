"""Episode-level checks before windowing: bad episodes (droid.episode_problem) and idle steps.

Idle steps (data.filter_idle, as the DROID and openpi recipes filter them): a teleoperated
episode starts and ends with the arm at rest while the operator gets ready or lets go. A step
moves when a pose coordinate, the observed gripper or the commanded gripper (action[:, 6])
changes by more than `threshold` to the next step; the steps before the first move and after
the last one are trimmed (the step where motion starts and the one where it ends are kept), and
an episode that never moves is skipped as "idle".
"""

from __future__ import annotations

import numpy as np

from controlvla_jax.data import droid

PER_STEP = ("image", "pose", "target", "gripper", "action", "masks")


def active_range(ep: dict, threshold: float) -> tuple[int, int]:
  """[start, stop) of the steps kept: (0, 0) when nothing moves."""
  signal = np.concatenate([ep["pose"], ep["gripper"], np.asarray(ep["action"])[:, 6:7]], 1)
  moves = (
    np.abs(np.diff(signal, axis=0)).max(1, initial=0.0) > threshold
    if len(signal) > 1
    else np.zeros(0, bool)
  )
  if not moves.any():
    return 0, 0
  first = int(np.argmax(moves))
  last = len(moves) - 1 - int(np.argmax(moves[::-1]))
  return first, last + 2


def check(ep: dict, *, success_only: bool, filter_idle: bool, threshold: float):
  """(episode, reason or None, idle steps trimmed); the episode trimmed when filtering idles."""
  reason = droid.episode_problem(ep, success_only)
  if reason or not filter_idle:
    return ep, reason, 0
  start, stop = active_range(ep, threshold)
  if stop == 0:
    return ep, "idle", 0
  trimmed = {k: (v[start:stop] if k in PER_STEP else v) for k, v in ep.items()}
  return trimmed, None, len(ep["pose"]) - (stop - start)
