"""Augmentation: one draw per window (identical crops over the T_o frames), masks follow frames."""

import numpy as np

from controlvla_jax.data import frames, pipeline


def test_training_windows_share_one_crop_over_their_frames(make_cfg, helpers):
  cfg = make_cfg("droid_7d", object_branch=True, batch_size=8)
  with pipeline.make_dataset(
    cfg,
    helpers.wide_stats("droid_7d"),
    helpers.fake_embed(),
    train=True,
    process_index=0,
    process_count=1,
  ) as it:
    batches = [next(it) for _ in range(4)]
  image = np.concatenate([b.observation.image for b in batches])
  masks = np.concatenate([b.observation.object_masks for b in batches])
  assert masks.shape == (32, 2, 2, 16, 16) and set(np.unique(masks)) <= {0, 1}
  static = masks[:, 0, 1].sum((1, 2)) > 0  # only the still scene has a second object
  assert 4 <= static.sum() < 32
  # The scene does not move, so equal crops give equal frames (and masks) within a window...
  np.testing.assert_array_equal(image[static, 0], image[static, 1])
  np.testing.assert_array_equal(masks[static, 0], masks[static, 1])
  # ...while windows differ from each other and from the unaugmented view.
  views = image[static, 0].reshape(static.sum(), -1)
  assert len({v.tobytes() for v in views}) > 1
  plain, plain_masks = frames.eval_transform(
    helpers.static_frame()[None], helpers.static_masks()[None], 16, cfg.data.crop_scale
  )
  assert not any(np.array_equal(v, plain[0]) for v in image[static, 0])
  assert any(not np.array_equal(m, plain_masks[0]) for m in masks[static, 0])


def test_masks_follow_the_image_geometry():
  m = np.zeros((1, 2, 24, 32), np.uint8)
  m[0, 0, 5:15, 8:20] = 1
  m[0, 1, 16:22, 24:30] = 1
  as_image = np.repeat((m[0, 0] * 255)[None, :, :, None], 3, -1)  # mask 0 drawn as a picture
  rng = np.random.default_rng(0)
  for _ in range(5):
    p = frames.sample_params(rng, 0.95, 5.0, (0.0, 0.0, 0.0, 0.0))  # geometry only
    img, masks = frames.transform(as_image, m, 16, p)
    agree = (img[0, :, :, 0] > 127) == (masks[0, 0] == 1)
    assert agree.mean() > 0.95  # bilinear vs nearest differ only on the rim
    assert masks[0, 1].sum() > 0


def test_eval_transform_without_crop_is_a_plain_resize():
  frame = np.random.default_rng(1).integers(0, 255, (24, 32, 3), dtype=np.uint8)
  out, none = frames.eval_transform(frame[None], None, 16, crop_scale=1.0)
  import cv2

  np.testing.assert_array_equal(out[0], cv2.resize(frame, (16, 16), interpolation=cv2.INTER_AREA))
  assert none is None


def test_colour_jitter_matches_its_definitions():
  frame = np.random.default_rng(2).integers(30, 220, (16, 16, 3), dtype=np.uint8)
  bright, _ = frames.transform(frame[None], None, 16, frames.Params(brightness=1.2))
  np.testing.assert_allclose(bright[0], np.clip(frame * 1.2, 0, 255), atol=1)
  grey, _ = frames.transform(frame[None], None, 16, frames.Params(saturation=0.0))
  np.testing.assert_allclose(
    grey[0], np.repeat((frame @ [0.299, 0.587, 0.114])[..., None], 3, -1), atol=1
  )
  flat, _ = frames.transform(frame[None], None, 16, frames.Params(contrast=0.0))
  assert np.ptp(flat[0]) <= 1  # zero contrast leaves only the mean grey
  turned, _ = frames.transform(frame[None], None, 16, frames.Params(hue=0.25))
  np.testing.assert_allclose(
    (turned[0] @ [0.299, 0.587, 0.114]).mean(), (frame @ [0.299, 0.587, 0.114]).mean(), atol=2
  )  # a hue turn keeps the brightness
  assert np.abs(turned[0].astype(int) - frame).mean() > 10


def test_decode_picks_a_reduced_scale_only_when_it_stays_large_enough():
  import cv2

  frame = np.random.default_rng(3).integers(0, 255, (180, 320, 3), dtype=np.uint8)
  jpeg = cv2.imencode(".jpg", frame)[1].tobytes()
  assert frames.decode(jpeg, 224).shape == (180, 320, 3)
  assert frames.decode(jpeg, 64).shape == (90, 160, 3)
  assert frames.decode(jpeg, 20).shape == (23, 40, 3)
