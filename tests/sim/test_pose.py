"""DROID conventions for the Sawyer hand: tool-frame angles and gripper closedness."""

from __future__ import annotations

import numpy as np

from controlvla_jax.data import actions
from controlvla_jax.sim import pose


def test_commanded_hand_orientation_is_droids_top_down_pose():
  # Meta-World's mocap quaternion [1, 0, 1, 0]: 90 degrees about y.
  hand = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
  angles = pose.tool_pose(np.zeros(3), hand)[3:]
  np.testing.assert_allclose(
    actions.euler_xyz_to_matrix(angles), actions.euler_xyz_to_matrix(pose.NEUTRAL_EULER), atol=1e-12
  )
  np.testing.assert_allclose(np.abs(angles), [np.pi, 0.0, 0.0], atol=1e-12)
  tool = hand @ pose.HAND_TO_TOOL
  np.testing.assert_allclose(tool[:, 2], [0.0, 0.0, -1.0])  # the approach axis points down


def test_tool_pose_keeps_a_yawed_hand_away_from_gimbal_lock():
  yaw = 0.3
  rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
  hand = rz @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
  roll, pitch, out_yaw = pose.tool_pose(np.zeros(3), hand)[3:]
  np.testing.assert_allclose([abs(roll), pitch, out_yaw], [np.pi, 0.0, yaw], atol=1e-12)


def test_gripper_conventions():
  assert pose.gripper_closedness(pose.FINGERS_OPEN) == 0.0
  assert pose.gripper_closedness(pose.FINGERS_CLOSED) == 1.0
  assert pose.gripper_closedness(0.065) == np.clip((0.1 - 0.065) / 0.07, 0, 1)
  for effort in (0.0, 0.65, 1.0):
    assert pose.gripper_effort(pose.gripper_command(effort)) == effort
  assert pose.gripper_command(-1.0) == 0.0  # every non-positive effort opens fully
