"""The server's JPEG round trip (`data.serve_jpeg_quality`): a served frame becomes the frame the
training pipeline would have read from a dataset written at that quality."""

import numpy as np
import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.data import frames, rlds


def _scene(seed: int, size: int = 64) -> np.ndarray:
  """Flat coloured boxes with sharp edges on a noisy brown ground: what chroma subsampling blurs."""
  r = np.random.default_rng(seed)
  img = np.clip(r.normal((110, 85, 70), 12, (size, size, 3)), 0, 255).astype(np.uint8)
  img[8:30, 5:28] = (220, 20, 20)
  img[10:34, 36:60] = (20, 20, 210)
  img[44:50, 30:36] = (30, 200, 40)
  return img


def test_round_trip_is_the_pipelines_frame_of_a_tfds_jpeg():
  import tensorflow_datasets as tfds

  rlds.import_tf()
  feature = tfds.features.Image(shape=(64, 64, 3), encoding_format="jpeg")
  for seed in range(3):
    img = _scene(seed)
    stored = feature.encode_example(img)  # the bytes a DROID-schema dataset holds (quality 95)
    read = frames.decode(stored, 64)  # the training pipeline's frame
    np.testing.assert_array_equal(frames.jpeg_round_trip(img, 95), read)
    assert np.abs(read.astype(int) - img.astype(int)).max() > 40  # not a near no-op at 64 px
  batch = np.stack([_scene(0), _scene(1)])[None]  # [1, 2, H, W, 3]: any leading shape
  out = frames.jpeg_round_trip(batch, 95)
  assert out.shape == batch.shape and out.dtype == np.uint8
  np.testing.assert_array_equal(out[0, 1], frames.jpeg_round_trip(_scene(1), 95))


def test_a_policy_with_a_quality_sees_round_tripped_frames_and_says_so(cfg, make_obs, make_policy):
  obs = make_obs(size=(48, 64))
  obs["image"] = np.stack([_scene(s)[:48] for s in range(len(obs["image"]))])
  raw, jpeg = make_policy(jpeg_quality=0), make_policy(jpeg_quality=95)
  want, want_masks = frames.eval_transform(
    frames.jpeg_round_trip(obs["image"], 95), obs["object_masks"], cfg.vision.image_size, 0.95
  )
  got = jpeg.prepare(obs)
  np.testing.assert_array_equal(got.image, want)
  np.testing.assert_array_equal(got.object_masks, want_masks)  # masks are not touched
  assert not np.array_equal(raw.prepare(obs).image, want)
  assert (raw.metadata["jpeg_quality"], jpeg.metadata["jpeg_quality"]) == (0, 95)


@pytest.mark.parametrize("quality", [-1, 101])
def test_a_quality_outside_0_to_100_is_refused(quality):
  with pytest.raises(config_lib.UserError, match="serve_jpeg_quality"):
    config_lib.get("tiny", [f"data.serve_jpeg_quality={quality}"])
