"""Mask overlays: only mask pixels change; the grid and the `overlay` command write images."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from PIL import Image

from controlvla_jax.objects import overlay


def scene():
  frame = np.full((10, 12, 3), 40, np.uint8)
  masks = np.zeros((2, 10, 12), np.uint8)
  masks[0, 2:6, 2:6] = 1
  masks[1, 5:9, 7:11] = 1
  return frame, masks


def test_draw_tints_mask_pixels_only():
  frame, masks = scene()
  out = overlay.draw(frame, masks, scale=3)
  assert out.shape == (30, 36, 3)
  inside = overlay.upscale(masks.any(0), 3)
  np.testing.assert_array_equal(out[~inside], 40)
  for i in range(2):
    pixels = out[overlay.upscale(masks[i], 3).astype(bool)].astype(int)
    colour = overlay.PALETTE[i].astype(int)
    assert np.all(np.abs(pixels - colour) <= np.abs(40 - colour))  # moved towards its colour
    assert np.any(np.all(pixels == colour, -1))  # the outline


def test_grid_picks_first_and_last_and_checks_shapes(tmp_path):
  frame, masks = scene()
  frames, stacks = np.repeat(frame[None], 5, 0), np.repeat(masks[None], 5, 0)
  steps = overlay.grid(frames, stacks, ["a", "b"], str(tmp_path / "g.png"), count=3)
  assert list(steps) == [0, 2, 4] and Image.open(tmp_path / "g.png").size[0] > 100
  with pytest.raises(ValueError, match="disagree"):
    overlay.grid(frames, stacks, ["a"], str(tmp_path / "bad.png"))


def test_overlay_command_on_a_written_dataset(tmp_path):
  from controlvla_jax.commands import overlay as command
  from controlvla_jax.data import writer

  frame, masks = scene()
  t_len = 4
  episode = {
    "steps": {
      "observation": {
        "wrist_image_left": np.stack([frame + 30 * t for t in range(t_len)]),  # GIF drops repeats
        "cartesian_position": np.zeros((t_len, 6)),
        "gripper_position": np.zeros((t_len, 1)),
        "object_masks": np.repeat(masks[None], t_len, 0),
      },
      "action": np.zeros((t_len, 7)),
      "language_instruction": "stack the blocks",
    },
    "episode_metadata": {"file_path": "lab/success/ep0/trajectory.h5"},
  }
  writer.write_dataset([episode], str(tmp_path), "tiny", image_shape=(10, 12, 3), num_objects=2)
  manifest = {
    "mask_image_key": "wrist_image_left",
    "episodes": [{"task": "t"}],
    "tasks": {"t": {"objects": ["red block", "blue block"]}},
  }
  (tmp_path / "tiny.collection.json").write_text(json.dumps(manifest))
  args = argparse.Namespace(
    data_dir=str(tmp_path),
    dataset="tiny",
    episode=0,
    out=str(tmp_path / "o.png"),
    image_key=None,
    names=None,
    frames=2,
    scale=2,
    video=str(tmp_path / "o.gif"),
  )
  assert command.run(args) == 0
  assert Image.open(tmp_path / "o.png").size[0] > 100
  assert Image.open(tmp_path / "o.gif").n_frames == t_len
  ep = command.read_episode(str(tmp_path), "tiny", 0, "wrist_image_left")
  np.testing.assert_array_equal(ep["masks"][0], masks)
  with pytest.raises(SystemExit, match="wrist_image_left"):
    command.run(argparse.Namespace(**{**vars(args), "image_key": "exterior_image_1_left"}))
