"""Tiny DROID-schema datasets written by the project's writer, and configs that read them.

`fixture` (24x32 frames, 2 object masks, one file; in this order, so each half has a usable one):
  0 "moving":  T=7, poses/actions/gripper hand-made, frame t a flat grey of 10 + 30 t
  1 one step, 2 empty (both skipped)
  3 "static":  T=5, one textured frame repeated (a still scene), a rectangle per mask
  4 NaN in an action, 5 a DROID failure path (both skipped)
`droidlike` (DROID's full schema at 24x32, 14 episodes in 3 files, 2 object masks): T = 8..12,
  each camera a flat grey of its own (wrist 40 + 10 t, exterior 1: 120, exterior 2: 200), three
  instructions (the first empty in every third episode), even episodes with 2 idle steps at the
  start and 1 at the end, episode 13 a failure.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controlvla_jax import config
from controlvla_jax.data import actions, normalize, writer
from controlvla_jax.models import config as mc

H, W, N = 24, 32, 2
SIZE = 16  # the model's image size in these tests
T_O, T_A = 2, 4


def moving_episode() -> dict:
  T = 7
  t = np.arange(T, dtype=np.float64)[:, None]
  pose = np.concatenate(
    [0.1 * t, 0.05 * t**2, 0.3 - 0.02 * t, 0.1 * t, -0.2 + 0.05 * t, 1.0 - 0.15 * t], 1
  )
  frames = np.broadcast_to((10 + 30 * t[:, :, None, None]).astype(np.uint8), (T, H, W, 3))
  masks = np.zeros((T, N, H, W), np.uint8)
  masks[:, 0, 4:10, 4:12] = 1
  return _episode(
    frames,
    pose,
    (t / T),
    np.concatenate([pose, 0.5 + 0.01 * t], 1),
    masks,
    "lab/success/2024-01-01/moving/trajectory.h5",
    ("pick up the cup", "grab the cup", ""),
  )


def static_frame() -> np.ndarray:
  y, x = np.mgrid[0:H, 0:W]
  frame = np.stack([8 * x, 10 * y, 128 + 0 * x], -1).astype(np.uint8)
  frame[6:14, 10:20] = (250, 250, 20)
  return frame


def static_masks() -> np.ndarray:
  masks = np.zeros((N, H, W), np.uint8)
  masks[0, 6:14, 10:20] = 1  # the yellow rectangle of static_frame()
  masks[1, 16:22, 2:8] = 1
  return masks


def static_episode() -> dict:
  T = 5
  r = np.random.default_rng(1)
  pose = np.cumsum(r.normal(0, 0.05, (T, 6)), 0)
  return _episode(
    np.repeat(static_frame()[None], T, 0),
    pose,
    np.zeros((T, 1)),
    r.normal(size=(T, 7)),
    np.repeat(static_masks()[None], T, 0),
    "lab/success/2024-01-02/static/trajectory.h5",
    ("", "open the drawer", ""),
  )


def commanded_poses(pose: np.ndarray) -> np.ndarray:
  """A controller's targets: a little ahead of every observed pose (a position controller lags)."""
  return pose + 0.01 * (1 + np.arange(len(pose), dtype=np.float64))[:, None]


def _episode(frames, pose, gripper, action, masks, path, texts) -> dict:
  steps = {
    "observation": {
      "wrist_image_left": np.asarray(frames),
      "cartesian_position": pose,
      "gripper_position": gripper,
      "object_masks": masks,
    },
    "action": action,
    "action_dict": {"cartesian_position": commanded_poses(pose)},
  }
  steps.update(
    zip(
      ("language_instruction", "language_instruction_2", "language_instruction_3"),
      texts,
      strict=True,
    )
  )
  return {"steps": steps, "episode_metadata": {"file_path": path}}


def bad_episodes() -> list[dict]:
  r = np.random.default_rng(2)

  def ep(T, path="lab/success/x/trajectory.h5"):
    return _episode(
      r.integers(0, 255, (T, H, W, 3), dtype=np.uint8),
      r.normal(size=(T, 6)),
      np.zeros((T, 1)),
      r.normal(size=(T, 7)),
      np.zeros((T, N, H, W), np.uint8),
      path,
      ("bad", "", ""),
    )

  nan = ep(4)
  nan["steps"]["action"][2, 3] = np.nan
  return [ep(1), ep(0), nan, ep(4, "lab/failure/2024-01-03/x/trajectory.h5")]


@pytest.fixture(scope="session")
def fixture_dir(tmp_path_factory):
  """data_dir holding `fixture/1.0.1`."""
  root = tmp_path_factory.mktemp("rlds")
  one_step, empty, nan, failure = bad_episodes()
  episodes = (e for e in [moving_episode(), one_step, empty, static_episode(), nan, failure])
  writer.write_dataset(episodes, str(root), "fixture", image_shape=(H, W, 3), num_objects=N)
  return root


DROIDLIKE_EPISODES = 14


def droidlike_episode(i: int) -> dict:
  r = np.random.default_rng(100 + i)
  T = 8 + i % 5
  t = np.arange(T, dtype=np.float64)[:, None]
  head, tail = (2, 1) if i % 2 == 0 else (0, 0)  # idle steps
  moving = np.clip(t - head, 0, T - 1 - tail - head)
  pose = np.concatenate(
    [
      0.3 + 0.02 * moving,
      0.01 * i + 0.01 * moving,
      0.2 + 0 * t,
      np.pi + 0 * t,
      0.05 * moving,
      0.1 * moving,
    ],
    1,
  )
  grip = np.clip(moving / T, 0, 1)
  cam = lambda v: np.broadcast_to(
    np.asarray(v, np.uint8)[..., None, None, None], (T, H, W, 3)
  ).copy()
  masks = np.zeros((T, N, H, W), np.uint8)
  masks[:, 0, 2:10, 3 + i % 4 : 12] = 1
  masks[: T // 2, 1, 14:20, 20:28] = 1
  target = pose + 0.01 + r.normal(0, 1e-3, pose.shape) * (moving > 0)
  steps = {
    "observation": {
      "wrist_image_left": cam(40 + 10 * t[:, 0]),
      "exterior_image_1_left": cam(120 + 0 * t[:, 0]),
      "exterior_image_2_left": cam(200 + 0 * t[:, 0]),
      "cartesian_position": pose,
      "gripper_position": grip,
      "object_masks": masks,
    },
    "action": np.concatenate([target, grip], 1),
    "action_dict": {"cartesian_position": target, "gripper_position": grip},
    "language_instruction": "" if i % 3 == 0 else f"put block {i} in the bowl",
    "language_instruction_2": f"block {i} into the bowl",
    "language_instruction_3": f"move block {i}",
  }
  kind = "failure" if i == DROIDLIKE_EPISODES - 1 else "success"
  return {
    "steps": steps,
    "episode_metadata": {"file_path": f"/droid_raw/1.0.1/LAB/{kind}/{i}/trajectory.h5"},
  }


@pytest.fixture(scope="session")
def droidlike_dir(tmp_path_factory):
  """data_dir holding `droidlike/1.0.1` (3 tfrecord files)."""
  root = tmp_path_factory.mktemp("droidlike")
  writer.write_dataset(
    (droidlike_episode(i) for i in range(DROIDLIKE_EPISODES)),
    str(root),
    "droidlike",
    image_shape=(H, W, 3),
    num_objects=N,
    num_shards=3,
  )
  return root


@pytest.fixture
def episodes() -> dict:
  """The two usable episodes as written (NumPy, DROID layout)."""
  return {"moving": moving_episode(), "static": static_episode()}


@pytest.fixture
def make_cfg(fixture_dir):
  """make_cfg(action_space="droid_7d", object_branch=False, **data_fields) -> ExperimentConfig."""
  return lambda *a, **kw: build_cfg(fixture_dir, *a, **kw)


@pytest.fixture
def helpers():
  """The module's plain helpers, for tests (conftest modules are not importable by name)."""
  import types

  return types.SimpleNamespace(
    wide_stats=wide_stats,
    fake_embed=fake_embed,
    windows_by_key=windows_by_key,
    build_cfg=build_cfg,
    static_frame=static_frame,
    static_masks=static_masks,
    droidlike_episode=droidlike_episode,
    DROIDLIKE_EPISODES=DROIDLIKE_EPISODES,
    bad_episodes=bad_episodes,
    moving_episode=moving_episode,
    H=H,
    W=W,
    N=N,
    SIZE=SIZE,
    T_O=T_O,
    T_A=T_A,
  )


def build_cfg(
  data_dir, action_space="droid_7d", object_branch=False, name="fixture", **data
) -> config.ExperimentConfig:
  d = actions.dims(action_space)
  model = mc.tiny(
    obs_horizon=T_O,
    action_horizon=T_A,
    action_dim=d,
    proprio_dim=d,
    object_branch=object_branch,
    text_dim=8,
    vision=dataclasses.replace(mc.TINY_VISION, image_size=SIZE),
    objects=mc.ObjectEncoderConfig(num_objects=N),
  )
  data = {"batch_size": 4, "shuffle_buffer": 32, **data}
  specs = (config.DatasetSpec(name, str(data_dir)),)
  return config.ExperimentConfig(
    model=model, data=config.DataConfig(datasets=specs, action_space=action_space, **data)
  )


def wide_stats(action_space: str) -> normalize.NormStats:
  """Statistics that leave values readable: proprio unchanged, actions divided by 1000."""
  d = actions.dims(action_space)
  return normalize.NormStats(
    normalize.Stats(np.zeros(d), np.ones(d), np.full(d, -1000.0), np.full(d, 1000.0)),
    normalize.Stats(np.zeros(d), np.ones(d), np.full(d, -1.0), np.ones(d)),
    action_space,
    scheme="quantile",
  )


def fake_embed(calls: list | None = None, dim: int = 8):
  """Deterministic text 'encoder': the string's length and first bytes; records its calls."""

  def embed(texts):
    if calls is not None:
      calls.append(list(texts))
    out = np.zeros((len(texts), dim), np.float32)
    for i, s in enumerate(texts):
      out[i, 0] = len(s)
      out[i, 1 : 1 + min(len(s), dim - 1)] = [ord(c) for c in s[: dim - 1]]
    return out

  return embed


def windows_by_key(cfg, **kw) -> dict:
  """{(file_path, step): window} of one eval pass (images still encoded)."""
  from controlvla_jax.data import pipeline

  windows, _ = pipeline.window_stream(cfg, train=False, **kw)
  return {(w["file_path"], int(w["step"])): w for w in windows}
