"""The MaskProvider interface: episode batching, fixed identities, validation, resizing."""

from __future__ import annotations

import numpy as np
import pytest

from controlvla_jax.objects import masks


class ColourProvider(masks.MaskProvider):
  """Marks the pixels of one exact colour per object; the prompt is colour names."""

  COLOURS = {"red": (255, 0, 0), "blue": (0, 0, 255), "green": (0, 255, 0)}

  def start(self, first_frame, prompt):
    self.colours = [np.array(self.COLOURS[p], np.uint8) for p in prompt]

  def track(self, frame):
    return np.stack([np.all(frame == c, -1) for c in self.colours]).astype(np.uint8)


def moving_squares(t_len=4, size=12) -> np.ndarray:
  frames = np.zeros((t_len, size, size, 3), np.uint8)
  for t in range(t_len):
    frames[t, 1:4, t : t + 3] = (255, 0, 0)
    frames[t, 7:10, 8 - t : 11 - t] = (0, 0, 255)
  return frames


def test_channel_i_is_prompt_i_at_every_step():
  frames = moving_squares()
  out = ColourProvider().masks_for_episode(frames, ["red", "blue", "green"])
  swapped = masks.masks_for_episode(ColourProvider(), frames, ["blue", "red", "green"])
  assert out.shape == (4, 3, 12, 12) and out.dtype == np.uint8
  np.testing.assert_array_equal(out[:, [1, 0, 2]], swapped)
  for t in range(4):
    assert out[t, 0, 1:4, t : t + 3].all() and out[t, 0].sum() == 9
  assert not out[:, 2].any()  # an absent object keeps its (empty) channel


def test_check_masks_rejects_bad_stacks():
  with pytest.raises(ValueError, match="shape"):
    masks.check_masks(np.zeros((2, 4, 4), np.uint8), 3, (4, 4))
  with pytest.raises(ValueError, match="0 or 1"):
    masks.check_masks(np.full((1, 4, 4), 255, np.uint8), 1, (4, 4))


def test_resize_masks_is_nearest_neighbour():
  small = np.array([[[1, 0], [0, 1]]], np.uint8)
  big = masks.resize_masks(small, (4, 6))
  np.testing.assert_array_equal(big[0, :2, :3], 1)
  np.testing.assert_array_equal(big[0, :2, 3:], 0)
  np.testing.assert_array_equal(big[0, 2:, 3:], 1)
  assert masks.resize_masks(big, (4, 6)) is big


def test_providers_satisfy_the_protocol():
  from controlvla_jax.objects import files

  assert isinstance(ColourProvider(), masks.MaskProvider)
  assert isinstance(files.FileMaskProvider("unused", 0), masks.MaskProvider)
