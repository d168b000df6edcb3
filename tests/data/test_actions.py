"""The 10-D relative action and the rotation math, against direct 4x4 transform algebra."""

import numpy as np
import pytest

from controlvla_jax.data import actions


def _rx(a):
  return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _ry(a):
  return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _rz(a):
  return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _homogeneous(pose6):
  """DROID's [x, y, z, roll, pitch, yaw] (extrinsic XYZ) as a 4x4 transform, written out."""
  T = np.eye(4)
  T[:3, :3] = _rz(pose6[5]) @ _ry(pose6[4]) @ _rx(pose6[3])
  T[:3, 3] = pose6[:3]
  return T


def _poses(n, seed=0):
  r = np.random.default_rng(seed)
  return np.concatenate(
    [
      r.normal(size=(n, 3)),
      r.uniform(-3, 3, (n, 1)),
      r.uniform(-1.4, 1.4, (n, 1)),
      r.uniform(-3, 3, (n, 1)),
    ],
    1,
  )


def test_euler_matches_extrinsic_xyz_composition():
  for p in _poses(20):
    np.testing.assert_allclose(
      actions.euler_xyz_to_matrix(p[3:]), _homogeneous(p)[:3, :3], atol=1e-12
    )
  angles = _poses(50)[:, 3:]
  back = actions.matrix_to_euler_xyz(actions.euler_xyz_to_matrix(angles))
  np.testing.assert_allclose(
    actions.euler_xyz_to_matrix(back), actions.euler_xyz_to_matrix(angles), atol=1e-12
  )


def test_relative_10d_is_inverse_current_times_target():
  cur, tgt = _poses(1, 1)[0], _poses(5, 2)
  grip = np.linspace(0, 1, 5)[:, None]
  rel = actions.relative_10d(cur, tgt, grip)
  for k in range(5):
    D = np.linalg.inv(_homogeneous(cur)) @ _homogeneous(tgt[k])
    expected = np.concatenate([D[:3, 3], D[0, :3], D[1, :3], grip[k]])  # rot6d: two rows
    np.testing.assert_allclose(rel[k], expected, atol=1e-12)


def test_relative_of_the_current_pose_is_identity():
  cur = _poses(1, 3)[0]
  rel = actions.relative_10d(cur, cur[None], np.ones((1, 1)))
  np.testing.assert_allclose(rel[0], [0, 0, 0, 1, 0, 0, 0, 1, 0, 1], atol=1e-12)


def test_relative_to_absolute_inverts_from_both_pose_formats():
  cur, tgt = _poses(1, 4)[0], _poses(6, 5)
  grip = np.full((6, 1), 0.25)
  rel = actions.relative_10d(cur, tgt, grip)
  from_6 = actions.relative_to_absolute(cur, rel)
  from_10 = actions.relative_to_absolute(actions.proprio(cur, np.zeros(1), "relative_10d"), rel)
  np.testing.assert_allclose(from_6, from_10, atol=1e-12)
  assert from_6.shape == (6, 7)
  np.testing.assert_allclose(from_6[:, :3], tgt[:, :3], atol=1e-12)
  np.testing.assert_allclose(
    actions.euler_xyz_to_matrix(from_6[:, 3:6]), actions.euler_xyz_to_matrix(tgt[:, 3:]), atol=1e-12
  )
  np.testing.assert_allclose(from_6[:, 6:], grip)
  as_6d = actions.relative_to_absolute(cur, rel, rotation="rot6d")
  np.testing.assert_allclose(
    as_6d[:, 3:9], actions.matrix_to_rot6d(actions.euler_xyz_to_matrix(tgt[:, 3:])), atol=1e-12
  )


def test_rot6d_to_matrix_orthonormalizes_a_noisy_prediction():
  R = actions.euler_xyz_to_matrix(_poses(10, 6)[:, 3:])
  noisy = actions.matrix_to_rot6d(R) + np.random.default_rng(7).normal(0, 0.05, (10, 6))
  M = actions.rot6d_to_matrix(noisy)
  np.testing.assert_allclose(
    M @ np.swapaxes(M, -1, -2), np.broadcast_to(np.eye(3), M.shape), atol=1e-12
  )
  np.testing.assert_allclose(np.linalg.det(M), 1.0, atol=1e-12)
  assert np.abs(M - R).max() < 0.2


def test_proprio_layouts():
  p = _poses(3, 8)
  g = np.full((3, 1), 0.5)
  assert actions.proprio(p, g, "droid_7d").tolist() == np.concatenate([p, g], 1).tolist()
  p10 = actions.proprio(p, g, "relative_10d")
  R = actions.euler_xyz_to_matrix(p[:, 3:])
  np.testing.assert_allclose(p10, np.concatenate([p[:, :3], R[:, 0, :], R[:, 1, :], g], 1))


def test_degenerate_6d_rotations_become_valid_rotations():
  for r6 in (np.zeros(6), np.array([0, 1, 0, 0, 2, 0.0]), np.array([0, 0, 3, 0, 0, 0.0])):
    R = actions.rot6d_to_matrix(r6)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
  targets = actions.absolute_targets(np.zeros(10), np.full((3, 10), 0.1), "relative_10d")
  assert np.isfinite(targets).all()  # a placeholder all-zero pose gives finite targets


def test_rot6d_is_the_first_two_rows_as_released():
  """The released pose_util's mat_to_rot6d is `mat[..., :2, :]` flattened, and its rot6d_to_mat
  stacks the orthonormalized vectors as rows: a +10 degree yaw reads as +10 degrees, not -10."""
  a = np.deg2rad(10.0)
  r6 = actions.matrix_to_rot6d(_rz(a))
  np.testing.assert_allclose(r6, [np.cos(a), -np.sin(a), 0, np.sin(a), np.cos(a), 0], atol=1e-15)
  back = actions.rot6d_to_matrix(r6)
  np.testing.assert_allclose(back, _rz(a), atol=1e-15)
  assert np.degrees(actions.matrix_to_euler_xyz(back)[2]) == pytest.approx(10.0)


def test_rotvec_round_trip_and_rodrigues():
  r = np.random.default_rng(9)
  v = np.concatenate(
    [r.normal(size=(200, 3)), [[np.pi, 0, 0], [0, -np.pi, 0], [2.2, -2.2, 0], [0, 0, 0]]]
  )
  v[-2] *= np.pi / np.linalg.norm(v[-2])  # exactly pi about a diagonal axis
  M = actions.rotvec_to_matrix(v)
  axis = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)
  for k in (0, 1, -2):  # against the rotation about the axis written out
    c, s_, (x, y, z) = np.cos(np.linalg.norm(v[k])), np.sin(np.linalg.norm(v[k])), axis[k]
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    np.testing.assert_allclose(M[k], np.eye(3) + s_ * K + (1 - c) * K @ K, atol=1e-12)
  np.testing.assert_allclose(
    M @ np.swapaxes(M, -1, -2), np.broadcast_to(np.eye(3), M.shape), atol=1e-12
  )
  back = actions.rotvec_to_matrix(actions.matrix_to_rotvec(M))
  np.testing.assert_allclose(back, M, atol=1e-12)
  assert np.linalg.norm(actions.matrix_to_rotvec(M), axis=-1).max() <= np.pi + 1e-12
