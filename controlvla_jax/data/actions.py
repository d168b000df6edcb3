"""End-effector poses and the two action spaces: the paper's 10-D relative action and DROID's 7-D.

DROID stores `cartesian_position` as [x, y, z, roll, pitch, yaw] with extrinsic XYZ Euler angles
(scipy's "xyz"): R = Rz(yaw) @ Ry(pitch) @ Rx(roll). The 6-D rotation (Zhou et al. 2019) is the
first two ROWS of R, row after row: [R[0, :], R[1, :]], as the released code has it
(umi/common/pose_util.py `mat_to_rot6d` / `rot6d_to_mat`), for proprio and actions alike, so an
imported released policy reads and writes rotations exactly as it was trained to. (The first two
columns would be the same numbers for R^T: a relative +10 degree yaw would decode as -10.)
UMI-style data records orientations as axis-angle vectors: `rotvec_to_matrix` /
`matrix_to_rotvec` convert them (Rodrigues, as scipy's Rotation.from_rotvec / as_rotvec).

relative_10d, for the current pose T_c = (R_c, p_c) and a target pose T_g = (R_g, p_g):
  [R_c^T (p_g - p_c) (3), rot6d(R_c^T R_g) (6), gripper (1)],
i.e. T_c^-1 T_g, the target seen from the current end-effector frame, and the absolute gripper
command. Proprio in this space is the current absolute pose [p (3), rot6d(R) (6), gripper (1)].
Pure NumPy: the pipeline, the server and the simulator call the same functions.
"""

from __future__ import annotations

import numpy as np

SPACES = {"relative_10d": 10, "droid_7d": 7}  # action space -> action dim (= proprio dim)
_EPS = 1e-9


def dims(action_space: str) -> int:
  """Action (and proprio) dimension of an action space."""
  if action_space not in SPACES:
    raise ValueError(f"unknown action space {action_space!r}; expected one of {sorted(SPACES)}")
  return SPACES[action_space]


def euler_xyz_to_matrix(rpy_Nx3: np.ndarray) -> np.ndarray:
  """[..., 3] extrinsic XYZ angles (radians) -> [..., 3, 3] rotation matrices."""
  r, p, y = np.moveaxis(np.asarray(rpy_Nx3, np.float64), -1, 0)
  cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
  rows = [
    [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
    [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
    [-sp, cp * sr, cp * cr],
  ]
  return np.stack([np.stack(row, -1) for row in rows], -2)


def matrix_to_euler_xyz(R_Nx3x3: np.ndarray) -> np.ndarray:
  """[..., 3, 3] -> [..., 3] extrinsic XYZ angles; at pitch = +-90 deg roll is set to 0."""
  R = np.asarray(R_Nx3x3, np.float64)
  pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
  locked = np.abs(R[..., 2, 0]) > 1.0 - 1e-9
  roll = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
  yaw = np.where(
    locked, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0])
  )
  return np.stack([roll, pitch, yaw], -1)


def matrix_to_rot6d(R_Nx3x3: np.ndarray) -> np.ndarray:
  """[..., 3, 3] -> [..., 6]: the first two rows, concatenated (the released convention)."""
  R = np.asarray(R_Nx3x3)
  return np.concatenate([R[..., 0, :], R[..., 1, :]], -1)


def rot6d_to_matrix(r6_Nx6: np.ndarray) -> np.ndarray:
  """[..., 6] -> [..., 3, 3] by Gram-Schmidt, so a predicted (not orthonormal) 6-D is valid; the
  two orthonormalized vectors and their cross product are the matrix's rows.

  A degenerate input (a zero column, or two parallel ones: e.g. an all-zero pose from a client
  that sends placeholders) is completed with the identity's columns instead of dividing by zero.
  """
  r6 = np.asarray(r6_Nx6, np.float64)
  a, b = r6[..., :3], r6[..., 3:]
  e1, e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
  a = np.where(np.linalg.norm(a, axis=-1, keepdims=True) < _EPS, e1, a)
  x = a / np.linalg.norm(a, axis=-1, keepdims=True)
  b = b - np.sum(x * b, -1, keepdims=True) * x
  fallback = e2 - np.sum(x * e2, -1, keepdims=True) * x
  fallback = np.where(
    np.linalg.norm(fallback, axis=-1, keepdims=True) < _EPS,
    np.cross(x, e2 + np.array([0.0, 0.0, 1.0])),
    fallback,
  )
  b = np.where(np.linalg.norm(b, axis=-1, keepdims=True) < _EPS, fallback, b)
  y = b / np.linalg.norm(b, axis=-1, keepdims=True)
  return np.stack([x, y, np.cross(x, y)], -2)


def rotvec_to_matrix(rotvec_Nx3: np.ndarray) -> np.ndarray:
  """[..., 3] axis-angle (radians, the axis scaled by the angle) -> [..., 3, 3] (Rodrigues)."""
  v = np.asarray(rotvec_Nx3, np.float64)
  theta = np.linalg.norm(v, axis=-1)[..., None, None]
  K = np.zeros((*v.shape[:-1], 3, 3))
  K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
  K = K - np.swapaxes(K, -1, -2)
  small = theta < 1e-8  # the series of sin(t)/t and (1 - cos(t))/t^2 about 0
  safe = np.where(small, 1.0, theta)
  a = np.where(small, 1.0 - theta**2 / 6, np.sin(safe) / safe)
  b = np.where(small, 0.5 - theta**2 / 24, (1.0 - np.cos(safe)) / safe**2)
  return np.eye(3) + a * K + b * (K @ K)


def matrix_to_rotvec(R_Nx3x3: np.ndarray) -> np.ndarray:
  """[..., 3, 3] -> [..., 3] axis-angle with the angle in [0, pi] (the inverse of
  `rotvec_to_matrix`), through the unit quaternion by Shepperd's method (the largest of
  w, x, y, z computed first), which is stable at every angle, pi included."""
  R = np.asarray(R_Nx3x3, np.float64)
  r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
  # 4 q_k^2 for k = w, x, y, z, and the off-diagonal sums and differences that give the rest.
  sq = np.stack(
    [1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22]
  )
  d21, d02, d10 = (
    R[..., 2, 1] - R[..., 1, 2],
    R[..., 0, 2] - R[..., 2, 0],
    R[..., 1, 0] - R[..., 0, 1],
  )
  s01, s02, s12 = (
    R[..., 0, 1] + R[..., 1, 0],
    R[..., 0, 2] + R[..., 2, 0],
    R[..., 1, 2] + R[..., 2, 1],
  )
  rows = [  # 4 q_k q (w, x, y, z), for each choice of the largest k
    [sq[0], d21, d02, d10],
    [d21, sq[1], s01, s02],
    [d02, s01, sq[2], s12],
    [d10, s02, s12, sq[3]],
  ]
  k = np.argmax(sq, axis=0)
  q = np.stack([np.stack(r, -1) for r in rows])  # [4, ..., 4]
  q = np.take_along_axis(q, k[None, ..., None], 0)[0]
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  q = np.where(q[..., :1] < 0, -q, q)  # w >= 0: the angle in [0, pi]
  norm = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
  angle = 2 * np.arctan2(norm, q[..., :1])
  return np.where(norm > 1e-12, q[..., 1:] / np.maximum(norm, 1e-300) * angle, 0.0)


def proprio(cartesian_Nx6: np.ndarray, gripper_Nx1: np.ndarray, action_space: str) -> np.ndarray:
  """The current pose in the model's representation: [..., 10] (xyz, rot6d, g) or [..., 7]."""
  cart, grip = np.asarray(cartesian_Nx6, np.float64), np.asarray(gripper_Nx1, np.float64)
  if dims(action_space) == 7:
    return np.concatenate([cart, grip], -1)
  rot = matrix_to_rot6d(euler_xyz_to_matrix(cart[..., 3:]))
  return np.concatenate([cart[..., :3], rot, grip], -1)


def relative_10d(
  current_Nx6: np.ndarray, target_Nx6: np.ndarray, gripper_Nx1: np.ndarray
) -> np.ndarray:
  """T_c^-1 T_g as [..., 10]; `current` broadcasts against `target` ([W, 1, 6] vs [W, T_a, 6])."""
  cur, tgt = np.asarray(current_Nx6, np.float64), np.asarray(target_Nx6, np.float64)
  Rc_T = np.swapaxes(euler_xyz_to_matrix(cur[..., 3:]), -1, -2)
  pos = np.einsum("...ij,...j->...i", Rc_T, tgt[..., :3] - cur[..., :3])
  rot = matrix_to_rot6d(Rc_T @ euler_xyz_to_matrix(tgt[..., 3:]))
  return np.concatenate([pos, rot, np.broadcast_to(gripper_Nx1, (*pos.shape[:-1], 1))], -1)


def relative_to_absolute(
  current_pose: np.ndarray, rel_Tx10: np.ndarray, *, rotation: str = "euler"
) -> np.ndarray:
  """Absolute targets of a relative_10d chunk (the inverse of `relative_10d`).

  Args:
    current_pose: [6] DROID cartesian_position (xyz + XYZ euler) or [10] proprio-style
      (xyz + rot6d + gripper; the gripper is ignored), unnormalized.
    rel_Tx10: [T, 10] unnormalized relative actions.
    rotation: "euler" returns [T, 7] = xyz + XYZ euler + gripper (what DROID's controller takes);
      "rot6d" returns [T, 10] = xyz + rot6d + gripper.
  """
  cur, rel = np.asarray(current_pose, np.float64), np.asarray(rel_Tx10, np.float64)
  if cur.shape[-1] == 6:
    Rc = euler_xyz_to_matrix(cur[3:])
  elif cur.shape[-1] == 10:
    Rc = rot6d_to_matrix(cur[3:9])
  else:
    raise ValueError(f"current pose must have 6 or 10 entries, got shape {cur.shape}")
  pos = cur[:3] + rel[..., :3] @ Rc.T
  R = Rc @ rot6d_to_matrix(rel[..., 3:9])
  rot = matrix_to_euler_xyz(R) if rotation == "euler" else matrix_to_rot6d(R)
  return np.concatenate([pos, rot, rel[..., 9:10]], -1)


def absolute_targets(
  current_proprio: np.ndarray, chunk_TxD: np.ndarray, action_space: str
) -> np.ndarray:
  """A chunk as absolute targets in the proprio representation, for the robot to execute as is.

  Every action of a relative_10d chunk is relative to the pose of the observation it was
  predicted from (the query frame), not to the pose at the time it executes; composing it with a
  later pose would drift by however far the robot moved since the query. The server therefore
  composes once, with the query's current pose.

  Args:
    current_proprio: [D] the query's current pose, unnormalized, as the robot sent it
      (relative_10d: xyz + rot6d + gripper).
    chunk_TxD: [T, D] unnormalized actions.
  Returns:
    float32 [T, D]: relative_10d -> xyz + rot6d + gripper command, absolute; droid_7d -> as is.
  """
  if dims(action_space) == 7:
    return np.asarray(chunk_TxD, np.float32)
  return relative_to_absolute(current_proprio, chunk_TxD, rotation="rot6d").astype(np.float32)


def target_to_droid(target_10: np.ndarray) -> np.ndarray:
  """[..., 10] absolute xyz + rot6d + gripper -> [..., 7] xyz + XYZ euler + gripper (DROID's)."""
  t = np.asarray(target_10, np.float64)
  euler = matrix_to_euler_xyz(rot6d_to_matrix(t[..., 3:9]))
  return np.concatenate([t[..., :3], euler, t[..., 9:10]], -1)


# Proprio representations (`data.proprio`): what the model reads per frame, from absolute poses.
#   "absolute"  [xyz (3), rot6d (6), gripper (1)] of the frame's pose: `proprio`.
#   "relative"  the released encoder's keys, in its (sorted) order: the frame's pose seen from the
#               current frame, xyz (3) + rot6d (6); its rotation seen from the episode's first
#               pose, rot6d (6); the gripper (1). The current frame's own pose is then the
#               identity, so the model reads motion, not where the robot stands.
PROPRIO = {"absolute": (10,), "relative": (3, 6, 6, 1)}


def proprio_keys(representation: str, action_space: str) -> tuple[int, ...]:
  """Sizes of the proprio vector's parts (the model's `proprio_keys` for "relative")."""
  if representation not in PROPRIO:
    raise ValueError(
      f"unknown proprio representation {representation!r}; expected one of {sorted(PROPRIO)}"
    )
  if representation == "absolute":
    return (dims(action_space),)
  if dims(action_space) != 10:
    raise ValueError("the relative proprio goes with the relative_10d action space")
  return PROPRIO[representation]


def relative_proprio(frames_Tx10: np.ndarray, start_10: np.ndarray) -> np.ndarray:
  """The released proprio of T_o frames (the last one current) from absolute 10-D poses.

  Args:
    frames_Tx10: [..., T_o, 10] absolute xyz + rot6d + gripper, oldest first.
    start_10: [..., 10] the episode's first pose (same representation).
  Returns:
    float64 [..., T_o, 16]: xyz and rot6d relative to the last frame, rot6d relative to the
    start, gripper.
  """
  f = np.asarray(frames_Tx10, np.float64)
  R = rot6d_to_matrix(f[..., 3:9])  # [..., T, 3, 3]
  Rc, pc = R[..., -1:, :, :], f[..., -1:, :3]
  Rc_T = np.swapaxes(Rc, -1, -2)
  pos = np.einsum("...ij,...j->...i", Rc_T, f[..., :3] - pc)
  rot = matrix_to_rot6d(Rc_T @ R)
  Rs = rot6d_to_matrix(np.asarray(start_10, np.float64)[..., None, 3:9])
  wrt_start = matrix_to_rot6d(np.swapaxes(Rs, -1, -2) @ R)
  return np.concatenate([pos, rot, wrt_start, f[..., 9:10]], -1)


def model_proprio(
  frames_TxD: np.ndarray, start_D: np.ndarray | None, representation: str
) -> np.ndarray:
  """The model's proprio from the absolute frames a robot (or the dataset) gives. [..., T_o, D']"""
  if representation == "absolute":
    return np.asarray(frames_TxD)
  if start_D is None:
    raise ValueError("the relative proprio needs the episode's first pose")
  return relative_proprio(frames_TxD, start_D)
