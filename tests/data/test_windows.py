"""Window contents against the hand-made episode: first, middle and last windows, pad masks."""

import numpy as np
import pytest

from controlvla_jax import types
from controlvla_jax.data import actions, pipeline, windows

MOVING = "lab/success/2024-01-01/moving/trajectory.h5"


def test_indices_by_hand():
  t, obs, act, pad = windows.indices(5, obs_horizon=2, action_horizon=3, offset=0)
  assert t.tolist() == [0, 1, 2, 3, 4]
  assert obs.tolist() == [[0, 0], [0, 1], [1, 2], [2, 3], [3, 4]]
  assert act.tolist() == [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]]
  assert pad.tolist() == [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 1], [0, 1, 1]]
  t, obs, act, pad = windows.indices(4, obs_horizon=3, action_horizon=2, offset=1)
  assert t.tolist() == [0, 1, 2]
  assert obs.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2]]
  assert act.tolist() == [[0, 1], [1, 2], [2, 2]]
  assert pad.tolist() == [[0, 0], [0, 0], [0, 1]]
  for T in (0, 1):
    assert len(windows.indices(T, 2, 4, 1)[0]) == 0


def test_droid_7d_windows(make_cfg, episodes):
  ep = episodes["moving"]["steps"]
  pose, grip, act = (
    ep["observation"]["cartesian_position"],
    ep["observation"]["gripper_position"],
    ep["action"],
  )
  got = {step: w for (path, step), w in _windows(make_cfg("droid_7d")).items() if path == MOVING}
  assert sorted(got) == list(range(7))  # every step is a decision step in droid_7d
  cases = {
    0: ([0, 0], [0, 1, 2, 3], [0, 0, 0, 0]),  # first: the first frame repeats
    3: ([2, 3], [3, 4, 5, 6], [0, 0, 0, 0]),  # middle
    4: ([3, 4], [4, 5, 6, 6], [0, 0, 0, 1]),
    6: ([5, 6], [6, 6, 6, 6], [0, 1, 1, 1]),
  }  # last: padded past the end
  for t, (obs_idx, act_idx, pad) in cases.items():
    w = got[t]
    np.testing.assert_allclose(w["proprio"], np.concatenate([pose, grip], 1)[obs_idx], rtol=1e-6)
    np.testing.assert_allclose(w["actions"], act[act_idx], rtol=1e-6)
    assert w["action_is_pad"].tolist() == [bool(p) for p in pad]


def test_relative_10d_windows_aim_at_the_commanded_poses(make_cfg, episodes):
  ep = episodes["moving"]["steps"]
  pose, act = ep["observation"]["cartesian_position"], ep["action"]
  goal = ep["action_dict"]["cartesian_position"]
  got = {
    step: w for (path, step), w in _windows(make_cfg("relative_10d")).items() if path == MOVING
  }
  assert sorted(got) == list(range(7))  # a commanded target exists at every step
  for t in (0, 2, 6):
    w = got[t]
    for k in range(4):
      j = min(t + k, 6)  # source step; its target is the pose commanded there
      expected = actions.relative_10d(pose[t], goal[j][None], act[j, 6:7][None])[0]
      np.testing.assert_allclose(w["actions"][k], expected, rtol=1e-5, atol=1e-6)
    assert w["action_is_pad"].tolist() == [t + k > 6 for k in range(4)]
  np.testing.assert_allclose(got[0]["actions"][0, :3], _rel_pos(pose[0], goal[0]), atol=1e-6)
  cur = got[2]["proprio"][-1]
  np.testing.assert_allclose(cur[:3], pose[2, :3], rtol=1e-6)
  np.testing.assert_allclose(cur[9], ep["observation"]["gripper_position"][2, 0], rtol=1e-6)


def test_relative_10d_windows_with_observed_targets(make_cfg, episodes):
  ep = episodes["moving"]["steps"]
  pose, act = ep["observation"]["cartesian_position"], ep["action"]
  cfg = make_cfg("relative_10d", action_target="observed")
  got = {step: w for (path, step), w in _windows(cfg).items() if path == MOVING}
  assert sorted(got) == list(range(6))  # the last step has no next pose to aim at
  for t in (0, 2, 5):
    w = got[t]
    for k in range(4):
      j = min(t + k, 5)  # source step; its target is the NEXT observation's pose
      expected = actions.relative_10d(pose[t], pose[j + 1][None], act[j, 6:7][None])[0]
      np.testing.assert_allclose(w["actions"][k], expected, rtol=1e-5, atol=1e-6)
    assert w["action_is_pad"].tolist() == [t + k > 5 for k in range(4)]


def test_commanded_targets_need_the_commanded_pose():
  ep = {
    "pose": np.zeros((3, 6)),
    "gripper": np.zeros((3, 1)),
    "action": np.zeros((3, 7)),
    "target": np.zeros((3, 6)),
    "image": np.zeros(3, object),
  }
  with pytest.raises(ValueError, match="action_target=observed"):
    windows.make_windows(ep, obs_horizon=2, action_horizon=4, action_space="relative_10d")
  w = windows.make_windows(
    ep, obs_horizon=2, action_horizon=4, action_space="relative_10d", action_target="observed"
  )
  assert len(w["step"]) == 2


def _rel_pos(cur, tgt):
  """R_cur^T (p_tgt - p_cur), with R_cur built from scratch (roll, then pitch, then yaw)."""
  r, p, y = cur[3:]
  Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
  Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
  Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
  return (Rz @ Ry @ Rx).T @ (tgt[:3] - cur[:3])


def test_batches_are_normalized_and_frames_follow_the_window(make_cfg, helpers, episodes):
  cfg = make_cfg("droid_7d", batch_size=7)
  with pipeline.make_dataset(
    cfg,
    helpers.wide_stats("droid_7d"),
    helpers.fake_embed(),
    train=False,
    process_index=0,
    process_count=1,
  ) as it:
    b = next(it)  # eval order: the moving episode's 7 windows first
  types.check(b)  # the shape annotations of controlvla_jax/types.py hold for the pipeline's batches
  obs = b.observation
  assert obs.image.shape == (7, 2, 16, 16, 3) and obs.image.dtype == np.uint8
  assert obs.proprio.shape == (7, 2, 7) and obs.proprio.dtype == np.float32
  assert b.actions.shape == (7, 4, 7) and b.action_is_pad.shape == (7, 4)
  assert obs.object_masks is None
  act = episodes["moving"]["steps"]["action"]
  np.testing.assert_allclose(b.actions[0] * 1000, act[:4], rtol=1e-5, atol=1e-4)
  grey = obs.image.astype(float).mean(axis=(2, 3, 4))  # frame t is a flat grey of 10 + 30 t
  np.testing.assert_allclose(
    grey, 10 + 30 * np.maximum(np.arange(7)[:, None] - 1 + np.arange(2), 0), atol=2
  )
  np.testing.assert_array_equal(obs.text_embedding, helpers.fake_embed()(["pick up the cup"] * 7))


def test_model_dims_must_match_the_action_space(make_cfg, helpers):
  cfg = make_cfg("droid_7d")
  cfg = cfg.__class__(**{**cfg.__dict__, "model": cfg.model.replace(action_dim=10)})
  with pytest.raises(ValueError, match="give action_dim=7, proprio_dim=7"):
    pipeline.make_dataset(
      cfg, helpers.wide_stats("droid_7d"), helpers.fake_embed(), process_index=0, process_count=1
    )
  with pytest.raises(ValueError, match="recompute them"):
    pipeline.make_dataset(
      make_cfg("droid_7d"),
      helpers.wide_stats("relative_10d"),
      helpers.fake_embed(),
      process_index=0,
      process_count=1,
    )


def _windows(cfg):
  windows, _ = pipeline.window_stream(cfg, train=False)
  return {(w["file_path"], int(w["step"])): w for w in windows}


def test_windows_with_stride_2_pick_every_other_frame_and_action(episodes):
  ep = _internal(episodes["moving"])
  w = windows.make_windows(
    ep, obs_horizon=2, action_horizon=4, action_space="droid_7d", frame_stride=2
  )
  assert w["step"].tolist() == list(range(7))  # every step is still a decision step
  t = 3
  np.testing.assert_array_equal(w["image"][t], ep["image"][[1, 3]])  # frames t - 2 and t
  np.testing.assert_allclose(w["actions"][t], ep["action"][[3, 5, 6, 6]], rtol=1e-6)  # t, t+2, ..
  assert w["action_is_pad"][t].tolist() == [False, False, True, True]  # t+4, t+6 lie past the end
  np.testing.assert_array_equal(w["image"][0], ep["image"][[0, 0]])  # the first frame repeats


def test_relative_proprio_is_the_identity_for_the_current_frame(episodes):
  ep = _internal(episodes["moving"])
  w = windows.make_windows(
    ep, obs_horizon=2, action_horizon=4, action_space="relative_10d", proprio="relative"
  )
  p = w["proprio"]
  assert p.shape == (7, 2, 16)
  identity6 = np.array([1, 0, 0, 0, 1, 0], np.float32)
  np.testing.assert_allclose(p[:, -1, :3], 0, atol=1e-6)  # the current pose seen from itself
  np.testing.assert_allclose(p[:, -1, 3:9], np.broadcast_to(identity6, (7, 6)), atol=1e-6)
  np.testing.assert_allclose(p[0, :, 9:15], np.broadcast_to(identity6, (2, 6)), atol=1e-6)  # start
  np.testing.assert_allclose(p[:, -1, 15], ep["gripper"][:, 0], rtol=1e-6)
  # The past frame's pose seen from the current one: T_c^-1 T_(t-1).
  t = 4
  rel = actions.relative_10d(ep["pose"][t], ep["pose"][t - 1][None], ep["gripper"][t - 1][None])[0]
  np.testing.assert_allclose(p[t, 0, :9], rel[:9], rtol=1e-5, atol=1e-6)


def test_start_pose_of_the_window_and_its_noise(episodes):
  """data.start_pose="window" (the released DROID pre-training) measures the rotation from each
  window's first frame; start_noise perturbs each window's start by its own draw, and the same
  draws give the same windows."""
  ep = _internal(episodes["moving"])
  kw = dict(obs_horizon=2, action_horizon=4, action_space="relative_10d", proprio="relative")
  identity6 = np.array([1, 0, 0, 0, 1, 0], np.float32)
  w = windows.make_windows(ep, start_pose="window", **kw)["proprio"]
  np.testing.assert_allclose(w[:, 0, 9:15], np.broadcast_to(identity6, (7, 6)), atol=1e-6)
  episode = windows.make_windows(ep, **kw)["proprio"]
  assert np.abs(w[3:, 1, 9:15] - episode[3:, 1, 9:15]).max() > 1e-2  # another start
  draws = windows.start_noise_draws(7, 0.05, np.random.default_rng(0))
  noisy = windows.make_windows(ep, start_noise=draws, **kw)["proprio"]
  np.testing.assert_array_equal(noisy[:, :, :9], episode[:, :, :9])  # only w.r.t. start moves
  moved = np.abs(noisy[:, :, 9:15] - episode[:, :, 9:15]).max(axis=(1, 2))
  assert (moved > 1e-3).all() and len(set(np.round(moved, 6))) == 7  # a draw per window
  again = windows.make_windows(ep, start_noise=draws, **kw)["proprio"]
  np.testing.assert_array_equal(again, noisy)


def _internal(ep):
  """A writer-layout episode (conftest) as the pipeline's internal layout (rlds.py)."""
  steps, obs = ep["steps"], ep["steps"]["observation"]
  return {
    "image": np.arange(len(obs["cartesian_position"])),
    "pose": obs["cartesian_position"],
    "target": steps["action_dict"]["cartesian_position"],
    "gripper": obs["gripper_position"],
    "action": steps["action"],
  }


def test_repeat_frame_keeps_each_objects_own_mask_and_stops_at_the_first_grasp(episodes):
  ep = _internal(episodes["moving"])
  T = len(ep["pose"])
  masks = np.zeros((T, 2, 4, 4), np.uint8)
  masks[:, 0, 0, :] = 1  # object 0: the top row; object 1: a pixel that moves with t
  for t in range(T):
    masks[t, 1, 3, t % 4] = 1
  ep["masks"] = masks
  ep["action"] = ep["action"].copy()
  ep["action"][:, 6] = [0, 0, 0, 0.9, 0.9, 0, 0]  # the first grasp at step 3
  repeat = windows.repeat_draws(ep, T, 1.0, np.random.default_rng(0))
  assert repeat.tolist() == [True, True, True, False, False, False, False]
  w = windows.make_windows(
    ep, obs_horizon=2, action_horizon=4, action_space="droid_7d", repeat=repeat
  )
  for t in range(T):
    want = [t, t] if repeat[t] else [max(t - 1, 0), t]
    np.testing.assert_array_equal(w["image"][t], ep["image"][want])
    np.testing.assert_array_equal(w["masks"][t], masks[want])  # object k keeps object k's mask
  assert not np.array_equal(
    w["masks"][2][:, 0], w["masks"][2][:, 1]
  )  # (the released bug copies the last object's)
  assert windows.repeat_draws(ep, T, 0.0, np.random.default_rng(0)).sum() == 0
