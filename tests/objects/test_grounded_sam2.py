"""GroundingDINO + SAM2 with tiny random models, saved and loaded from directories as real weights.

Random weights segment nothing in particular, so these tests check the wiring: shapes and dtypes,
channel i being prompt[i] on every frame whatever order objects are registered in, objects
without a box staying empty, and that forgetting old memory changes no output.
"""

import numpy as np
import pytest

pytest.importorskip("transformers")
import torch  # noqa: E402

from controlvla_jax.objects import grounded_sam2  # noqa: E402

T, H, W = 7, 40, 56
NAMES = ["green toy", "blue bowl", "cup"]
BOXES = np.array([[2, 3, 30, 36], [28, 6, 54, 30], [10, 20, 40, 39]], np.float32)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
  """Two shared cores: one torch thread is many times faster for models this small."""
  before = torch.get_num_threads()
  torch.set_num_threads(1)
  yield
  torch.set_num_threads(before)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
  return grounded_sam2.save_tiny(tmp_path_factory.mktemp("tiny_gsam2"))


@pytest.fixture(scope="module")
def provider(dirs):
  return grounded_sam2.GroundedSam2Provider.from_dirs(*dirs, box_threshold=0.0)


@pytest.fixture(scope="module")
def frames():
  y, x = np.mgrid[0:H, 0:W]
  base = np.stack([4 * x, 6 * y, 90 + 0 * x], -1)
  return np.stack([np.roll(base, 2 * t, axis=1) for t in range(T)]).astype(np.uint8)


def test_loaded_from_dirs_like_real_weights(dirs, provider):
  detector, _, segmenter = grounded_sam2.tiny_models()  # the same seed: the saved weights
  for loaded, built in ((provider.detector, detector), (provider.segmenter, segmenter)):
    saved = built.state_dict()
    for name, value in loaded.state_dict().items():
      torch.testing.assert_close(value, saved[name], rtol=0, atol=0)
  assert provider.processor.tokenizer("cup", add_special_tokens=False)["input_ids"] == [1]


def test_names_give_uint8_masks_T_N_H_W(provider, frames):
  boxes, scores = provider.detect(frames[0], NAMES)
  assert boxes.shape == (3, 4) and np.isfinite(boxes).all() and (scores > 0).all()
  assert (boxes[:, [0, 2]] > -W).all() and (boxes[:, [1, 3]] < 2 * H).all()  # pixels, not [0, 1]
  masks = provider.masks_for_episode(frames, NAMES)
  assert masks.shape == (T, 3, H, W) and masks.dtype == np.uint8
  assert set(np.unique(masks)) <= {0, 1}


def _by_boxes(provider, frames, boxes):
  return provider.masks_for_episode(frames, np.asarray(boxes, np.float32))


def test_channel_i_is_prompt_i_on_every_frame_in_any_order(provider, frames):
  masks = _by_boxes(provider, frames, BOXES)
  assert masks[:, 0].any() and (masks[:, 0] != masks[:, 1]).any()  # not vacuous
  order = [2, 0, 1]
  permuted = _by_boxes(provider, frames, BOXES[order])
  np.testing.assert_array_equal(permuted, masks[:, order])


def test_an_object_without_a_box_is_empty_and_leaves_the_others_alone(provider, frames):
  masks = _by_boxes(provider, frames, BOXES)
  missing = BOXES.copy()
  missing[1] = np.nan
  partial = _by_boxes(provider, frames, missing)
  assert not partial[:, 1].any()
  np.testing.assert_array_equal(partial[:, [0, 2]], masks[:, [0, 2]])
  nothing = provider.spawn()
  nothing.box_threshold = 2.0  # no detection can pass
  assert not nothing.masks_for_episode(frames, NAMES).any()


def test_points_prompt_one_click_per_object(provider, frames):
  points = (BOXES[:, :2] + BOXES[:, 2:]) / 2
  masks = provider.masks_for_episode(frames, points)
  assert masks.shape == (T, 3, H, W)


def test_forgetting_old_memory_changes_no_mask(dirs, provider, frames):
  long = np.concatenate([frames, frames[::-1]])  # 14 frames, past the 4-frame memory window
  everything = grounded_sam2.GroundedSam2Provider.from_dirs(*dirs, keep_all_memory=True)
  np.testing.assert_array_equal(
    _by_boxes(provider, long, BOXES), _by_boxes(everything, long, BOXES)
  )
  session = provider._session
  assert len(session.processed_frames) == 1
  assert all(
    len(o["non_cond_frame_outputs"]) == provider.history == 4
    for o in session.output_dict_per_obj.values()
  )
  assert all(
    len(o["non_cond_frame_outputs"]) == len(long) - 1
    for o in everything._session.output_dict_per_obj.values()
  )


def test_greedy_assignment_gives_each_object_its_own_box():
  scores = np.array([[0.9, 0.8, 0.1], [0.95, 0.2, 0.1], [0.3, 0.2, 0.2]])
  np.testing.assert_array_equal(grounded_sam2.assign(scores, 0.5), [1, 0, -1])


def test_bad_names_and_prompts_are_refused(provider, frames):
  with pytest.raises(ValueError, match="without '.'"):
    provider.start(frames[0], ["a cup. a bowl", "toy", "box"])
  with pytest.raises(ValueError, match="boxes"):
    provider.start(frames[0], np.zeros((2, 3), np.float32))
  with pytest.raises(ValueError, match="cannot find"):
    grounded_sam2.phrase_spans(provider.processor.tokenizer, ["cup"], [2, 5, 3])
  with pytest.raises(ValueError, match="frame of shape"):
    provider.start(frames[0], BOXES)
    provider.track(frames[0, :20])
