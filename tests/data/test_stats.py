"""Normalization statistics of the pipeline's stream against NumPy on the same data."""

import numpy as np
import pytest

from controlvla_jax.data import actions, normalize, pipeline, stats

T_O = 2  # the fixture configs' observation horizon (tests/data/conftest.py)


def _expected(episodes, space, T_a=4):
  """Every non-padded action of every window, and every proprio frame of every window (T_o
  frames, the first repeated at the episode's start), by loops."""
  acts, prop = [], []
  for ep in episodes.values():
    o = ep["steps"]["observation"]
    pose, grip, act = o["cartesian_position"], o["gripper_position"], ep["steps"]["action"]
    T = len(pose)
    last = T - 1  # commanded targets: every step is a decision step
    for t in range(last + 1):
      for i in range(T_O):
        f = max(t - (T_O - 1 - i), 0)
        prop.append(actions.proprio(pose[f], grip[f], space))
      for k in range(T_a):
        j = t + k
        if j > last:
          continue
        if space == "droid_7d":
          acts.append(act[j])
        else:
          goal = ep["steps"]["action_dict"]["cartesian_position"]
          acts.append(actions.relative_10d(pose[t], goal[j][None], act[j, 6:7][None])[0])
  return np.array(acts), np.array(prop)


@pytest.mark.parametrize("space", ["droid_7d", "relative_10d"])
def test_stats_match_numpy(make_cfg, episodes, space, tmp_path):
  got = stats.compute_stats(make_cfg(space), progress=False)
  acts, prop = _expected(episodes, space)
  for s, x in ((got.actions, acts), (got.proprio, prop)):
    assert s.count == len(x)
    np.testing.assert_allclose(s.mean, x.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.std, x.std(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(s.q01, np.percentile(x, 1, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.q99, np.percentile(x, 99, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.min, x.min(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.max, x.max(0), rtol=1e-5, atol=1e-6)
  assert got.action_space == space
  got.save(tmp_path / "norm_stats.json")
  back = normalize.NormStats.load(tmp_path / "norm_stats.json")
  np.testing.assert_array_equal(back.actions.q99, got.actions.q99)
  np.testing.assert_array_equal(back.normalize_proprio(prop), got.normalize_proprio(prop))


def test_accumulator_streams_exact_moments_and_samples_percentiles():
  r = np.random.default_rng(0)
  x = np.concatenate([r.normal(3, 2, (20_000, 2)), r.uniform(-1, 1, (20_000, 2))], 1)
  full, small = stats.Accumulator(4, reservoir=10**6), stats.Accumulator(4, reservoir=5_000)
  for chunk in np.array_split(x, 37):
    full.add(chunk)
    small.add(chunk)
  for acc in (full, small):
    s = acc.stats()
    assert s.count == len(x)
    np.testing.assert_allclose(s.mean, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s.std, x.std(0), rtol=1e-10)
  np.testing.assert_array_equal(full.stats().q01, np.percentile(x, 1, axis=0))
  assert len(small.sample) == 5_000
  below = (x <= small.stats().q99).mean(0)  # a uniform sample's q99 holds ~99% of all rows
  np.testing.assert_allclose(below, 0.99, atol=0.005)  # ~3.5 standard errors at 5000 samples
  late = np.isin(small.sample[:, 0], x[10_000:, 0]).mean()  # early and late rows drawn alike
  assert 0.45 < late < 0.55


def test_per_step_action_stats_hold_one_range_per_chunk_position(make_cfg, episodes, tmp_path):
  import dataclasses

  cfg = make_cfg("relative_10d")
  cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, action_stats="per_step"))
  got = stats.compute_stats(cfg, progress=False)
  T_a = cfg.model.action_horizon
  # Every window's whole chunk by loops: padded positions repeat the last real action.
  chunks = []
  for ep in episodes.values():
    pose = ep["steps"]["observation"]["cartesian_position"]
    goal = ep["steps"]["action_dict"]["cartesian_position"]
    grip = ep["steps"]["action"][:, 6:7]
    last = len(pose) - 1
    for t in range(last + 1):
      j = np.minimum(t + np.arange(T_a), last)
      chunks.append(actions.relative_10d(pose[t], goal[j], grip[j]))
  chunks = np.stack(chunks)  # [W, T_a, 10]
  assert got.per_step and got.actions.mean.shape == (T_a, 10)
  np.testing.assert_allclose(got.actions.min, chunks.min(0), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(got.actions.max, chunks.max(0), rtol=1e-5, atol=1e-6)
  # The first position spans less than the last: the point of the option.
  assert np.ptp(chunks[:, 0, :3], 0).sum() < np.ptp(chunks[:, -1, :3], 0).sum()
  # Exact round trip, a prefix takes the first positions' ranges, the file keeps the shape.
  np.testing.assert_allclose(
    got.unnormalize_actions(got.normalize_actions(chunks)), chunks, rtol=1e-5, atol=1e-6
  )
  prefix = chunks[0, :3]
  np.testing.assert_array_equal(got.normalize_actions(prefix), got.normalize_actions(chunks[0])[:3])
  n = got.normalize_actions(chunks)
  assert np.abs(n[..., :3]).max() <= 1.0 + 1e-5
  got.save(tmp_path / "norm_stats.json")
  back = normalize.NormStats.load(tmp_path / "norm_stats.json")
  assert back.per_step
  np.testing.assert_array_equal(back.normalize_actions(chunks), n)
  with pytest.raises(ValueError, match="chunk positions"):
    got.normalize_actions(np.zeros((T_a + 1, 10)))
  # The pipeline's config check: pooled stats for a per-step config, and an unknown mode.
  pooled = stats.compute_stats(make_cfg("relative_10d"), progress=False)
  with pytest.raises(ValueError, match="recompute them"):
    pipeline.check_config(cfg, pooled)
  pipeline.check_config(cfg, got)
  bad = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, action_stats="perstep"))
  with pytest.raises(ValueError, match="expected one of"):
    pipeline.check_config(bad)


def test_proprio_stats_pool_frames(make_cfg, episodes):
  """The relative proprio (the released keys) of a moving episode normalizes into [-1, 1] on
  every frame of every window, as the released normalizer's B x T_o pooling gives: with the
  current frame alone the current relative position has a zero range and the previous frame's
  offset passes through unscaled."""
  import dataclasses

  cfg = make_cfg("relative_10d", proprio="relative")
  cfg = dataclasses.replace(
    cfg, model=dataclasses.replace(cfg.model, proprio_dim=16, proprio_keys=(3, 6, 6, 1))
  )
  got = stats.compute_stats(cfg, progress=False)
  assert got.proprio.count % T_O == 0
  frames = pipeline_windows(episodes, cfg.model.action_horizon)
  assert got.proprio.count == frames.shape[0] * T_O
  x = got.normalize_proprio(frames.reshape(-1, 16))
  assert np.abs(x).max() <= 1.0 + 1e-6, np.abs(x).max(0)
  lo, hi = got.proprio.bounds("minmax")
  assert (hi[:3] - lo[:3] > 1e-3).all()  # the history frames' offsets give the position a range
  # The previous frame's offset is scaled into [-1, 1], where the current frame's range alone
  # (zero) would have passed it through: here it reaches |x| = 1 on some coordinate.
  assert np.isclose(np.abs(x[:, :3]).max(), 1.0, atol=1e-6)


def pipeline_windows(episodes, action_horizon: int) -> np.ndarray:
  """[W, T_o, 16] relative proprio of the fixture's usable episodes, by make_windows."""
  from controlvla_jax.data import windows

  out = []
  for ep in episodes.values():
    steps = ep["steps"]
    o = steps["observation"]
    w = windows.make_windows(
      {
        "pose": o["cartesian_position"],
        "target": steps["action_dict"]["cartesian_position"],
        "gripper": o["gripper_position"],
        "action": steps["action"],
      },
      obs_horizon=T_O,
      action_horizon=action_horizon,
      action_space="relative_10d",
      proprio="relative",
    )
    out.append(w["proprio"])
  return np.concatenate(out)
