"""Absolute targets back into a reply's own units (NumPy only), for an `action_prefix`.

A `relative_10d` action is the target seen from the query pose: [R_c^T (p_g - p_c) (3),
rot6d(R_c^T R_g) (6), gripper (1)], where the query pose is [p_c (3), rot6d(R_c) (6), gripper]
and a rot6d is the first two rows of the rotation matrix, row after row (the released
ControlVLA convention). The server
composes a reply's actions with its query pose into `targets`; `relative_to` undoes that with a
later query pose, so the actions a robot is about to execute can be sent as the next request's
prefix. `droid_7d` actions are absolute: they pass unchanged.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
  """[..., 6] -> [..., 3, 3] by Gram-Schmidt (as the server reads a rot6d): the two vectors are
  the first two rows."""
  r6 = np.asarray(r6, np.float64)
  a, b = r6[..., :3], r6[..., 3:]
  x = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), _EPS)
  b = b - np.sum(x * b, -1, keepdims=True) * x
  y = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), _EPS)
  return np.stack([x, y, np.cross(x, y)], -2)


def relative_to(query_pose: np.ndarray, targets: np.ndarray, action_space: str) -> np.ndarray:
  """Absolute targets [T, D] as actions relative to `query_pose` [D] (the request's latest
  proprio). -> float32 [T, D]."""
  targets = np.asarray(targets, np.float64)
  if action_space != "relative_10d":
    return targets.astype(np.float32)
  cur = np.asarray(query_pose, np.float64)
  rc_t = rot6d_to_matrix(cur[3:9]).T
  pos = (targets[:, :3] - cur[:3]) @ rc_t.T
  rot = rc_t @ rot6d_to_matrix(targets[:, 3:9])  # [T, 3, 3]
  rot6d = np.concatenate([rot[:, 0, :], rot[:, 1, :]], -1)
  return np.concatenate([pos, rot6d, targets[:, 9:10]], -1).astype(np.float32)
