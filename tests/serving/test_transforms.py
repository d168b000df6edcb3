"""The serving chain's input transforms are the pipeline's: a robot's frames, masks and poses
become exactly what the data pipeline makes of the same episode's window in evaluation."""

import types

import numpy as np
import pytest

from controlvla_jax.config import DataConfig
from controlvla_jax.data import actions, frames, packing, stages
from controlvla_jax.data.normalize import NormStats, Stats
from controlvla_jax.serving import transforms
from controlvla_jax.serving.policy import identity_norm_stats
from controlvla_jax.serving.request import PrefixRequest, RobotObservation

SIZE = 32


def _scene(t: int, h: int = 144, w: int = 200) -> np.ndarray:
  """A smooth, textured RGB frame (JPEG keeps it close, so the round trip is visible but small)."""
  y, x = np.mgrid[:h, :w]
  rgb = [128 + 100 * np.sin((x + 7 * t) / 9.0 + c) * np.cos(y / 13.0 - c) for c in range(3)]
  return np.stack(rgb, -1).astype(np.uint8)


@pytest.mark.parametrize(
  "geometry", [{}, {"image_crop_left": 0.25, "resize_interpolation": "cubic"}]
)
def test_served_frames_and_masks_equal_the_pipelines_frame_stage(cfg, geometry):
  # Frames more than twice the model's side: the pipeline decodes their JPEGs at a reduced scale.
  data = DataConfig(crop_scale=0.9, serve_jpeg_quality=90, **geometry)
  image = np.stack([_scene(t) for t in range(cfg.obs_horizon)])
  masks = np.zeros((cfg.obs_horizon, 2, *image.shape[1:3]), np.uint8)
  masks[:, 0, 20:90, 30:150], masks[:, 1, 100:, :60] = 1, 1
  ns = types.SimpleNamespace  # what FrameStage reads of an ExperimentConfig
  stage_cfg = ns(data=data, model=ns(vision=ns(image_size=SIZE)))
  packed = packing.pack_masks(masks)
  window = {
    "image": [frames.jpeg_encode(f, data.serve_jpeg_quality) for f in image],
    "masks": packed["bits"],
    "mask_width": packed["width"],
    "source": 0,
    "index": 0,
  }
  want = stages.FrameStage(stage_cfg, False, [], (0, 0))(window)

  stats = identity_norm_stats(cfg)
  inputs = transforms.InputTransforms(
    stats,
    "absolute",
    SIZE,
    data.crop_scale,
    data.serve_jpeg_quality,
    cfg.action_horizon,
    crop_left=data.image_crop_left,
    interpolation=data.resize_interpolation,
  )
  pose = np.zeros((cfg.obs_horizon, 10), np.float32)
  pose[:, [3, 7]] = 1.0
  got = inputs(RobotObservation(image, pose, "x", object_masks=masks))
  np.testing.assert_array_equal(got.image, want["image"])
  np.testing.assert_array_equal(got.object_masks, want["masks"])
  # And not merely a resize of the frames as sent: the codec and the reduced decode show.
  plain = frames.eval_transform(image, masks, SIZE, data.crop_scale, **frames.geometry(data))[0]
  assert not np.array_equal(got.image, plain)


def test_proprio_and_prefix_are_normalized_as_the_pipeline_normalizes(cfg):
  rng = np.random.default_rng(0)
  t, d = cfg.obs_horizon, cfg.action_dim
  r6 = actions.matrix_to_rot6d(np.eye(3))
  pose = np.concatenate(
    [rng.normal(size=(t, 3)), np.tile(r6, (t, 1)), rng.uniform(size=(t, 1))], 1
  ).astype(np.float32)
  start = np.concatenate([rng.normal(size=3), r6, [0.5]]).astype(np.float32)
  prefix = PrefixRequest(rng.normal(size=(4, d)).astype(np.float32), "hard", 4)
  image = np.zeros((t, 8, 8, 3), np.uint8)
  for representation in ("absolute", "relative"):
    model_proprio = actions.model_proprio(pose, start, representation)  # windows.py's call
    stats = NormStats(
      Stats.from_samples(rng.normal(size=(50, d))),
      Stats.from_samples(rng.normal(size=(50, model_proprio.shape[-1]))),
    )
    inputs = transforms.InputTransforms(stats, representation, SIZE, 1.0, 0, cfg.action_horizon)
    got = inputs(RobotObservation(image, pose, "x", pose_start=start), prefix)
    np.testing.assert_array_equal(got.proprio, stats.normalize_proprio(model_proprio))  # batches.py
    np.testing.assert_array_equal(got.prefix.actions[:4], stats.normalize_actions(prefix.actions))
    assert not got.prefix.actions[4:].any() and np.array_equal(got.query_pose, pose[-1])
