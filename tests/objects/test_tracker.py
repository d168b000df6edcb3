"""The per-connection tracker: every new frame tracked once, in order; seen frames recognized."""

import argparse

import numpy as np
import pytest

from controlvla_jax.objects import masks as masks_lib, tracker as tracker_lib

H, W = 12, 16
PROMPT = ["cup", "bowl"]


class Recorder(masks_lib.MaskProvider):
  """Object i is where the red channel holds i + 1 (and the frame's step sits in green)."""

  def __init__(self):
    self.calls = []

  def start(self, first_frame, prompt):
    self.calls.append(("start", int(first_frame[0, 0, 1]), tuple(prompt)))
    self.n = len(prompt)

  def track(self, frame):
    self.calls.append(("track", int(frame[0, 0, 1])))
    return (frame[None, ..., 0] == np.arange(1, self.n + 1)[:, None, None]).astype(np.uint8)


def frame(step: int, size=(H, W)) -> np.ndarray:
  """Frame `step`: cup and bowl columns that move with the step, the step in green."""
  f = np.zeros((*size, 3), np.uint8)
  f[..., 1] = step
  f[:, step % size[1], 0] = 1
  f[:, (step + 5) % size[1], 0] = 2
  return f


def expected(steps) -> np.ndarray:
  """uint8 [T, 2, H, W]: the cup's then the bowl's column at each step."""
  out = np.zeros((len(steps), 2, H, W), np.uint8)
  for i, s in enumerate(steps):
    out[i, 0, :, s % W] = out[i, 1, :, (s + 5) % W] = 1
  return out


def test_sliding_windows_track_each_frame_once_in_order_with_fixed_identities():
  provider = Recorder()
  tracker = tracker_lib.PromptTracker(provider)
  windows = [[0, 0]] + [[t - 1, t] for t in range(1, 6)]  # a broker's windows, T_o = 2
  for steps in windows:
    out = tracker.update(np.stack([frame(s) for s in steps]), PROMPT)
    np.testing.assert_array_equal(out, expected(steps))  # channel i is PROMPT[i] every step
  assert provider.calls == [("start", 0, ("cup", "bowl"))] + [("track", t) for t in range(6)]
  assert tracker.frames_tracked == 6


def test_skipped_frames_are_all_new_and_old_frames_of_a_first_window_take_its_masks():
  provider = Recorder()
  tracker = tracker_lib.PromptTracker(provider)
  first = tracker.update(np.stack([frame(3), frame(4)]), PROMPT)  # history from before the prompt
  np.testing.assert_array_equal(first, expected([4, 4]))
  out = tracker.update(np.stack([frame(9), frame(10)]), PROMPT)  # a query every 5 steps
  np.testing.assert_array_equal(out, expected([9, 10]))
  assert provider.calls == [
    ("start", 4, ("cup", "bowl")),
    ("track", 4),
    ("track", 9),
    ("track", 10),
  ]


def test_a_new_episode_on_request_prompt_change_or_frame_size():
  provider = Recorder()
  tracker = tracker_lib.PromptTracker(provider)
  tracker.update(np.stack([frame(0), frame(1)]), PROMPT)
  tracker.update(np.stack([frame(1), frame(2)]), PROMPT, episode_start=True)
  tracker.update(np.stack([frame(2), frame(3)]), ["bowl", "cup"])
  big = np.stack([frame(3, (H + 4, W)), frame(4, (H + 4, W))])
  assert tracker.update(big, ["bowl", "cup"]).shape == (2, 2, H + 4, W)
  starts = [c for c in provider.calls if c[0] == "start"]
  assert starts == [
    ("start", 1, ("cup", "bowl")),
    ("start", 2, ("cup", "bowl")),
    ("start", 3, ("bowl", "cup")),
    ("start", 4, ("bowl", "cup")),
  ]
  assert len(provider.calls) == 2 * len(starts)  # each start tracks only the prompted frame


def test_masks_of_the_wrong_shape_are_refused():
  class Broken(Recorder):
    def track(self, frame):
      return super().track(frame)[:1]

  with pytest.raises(ValueError, match="expected masks of shape"):
    tracker_lib.PromptTracker(Broken()).update(frame(0)[None], PROMPT)


def test_serve_options():
  parser = argparse.ArgumentParser()
  tracker_lib.add_arguments(parser)
  assert tracker_lib.from_args(parser.parse_args([])) is None
  for argv in (["--detector", "d"], ["--segmenter-provider", "grounded_sam2", "--detector", "d"]):
    with pytest.raises(SystemExit):
      tracker_lib.from_args(parser.parse_args(argv))
  with pytest.raises(SystemExit):
    parser.parse_args(["--segmenter-provider", "sam3"])


@pytest.fixture
def one_torch_thread():
  pytest.importorskip("transformers")
  import torch

  before = torch.get_num_threads()
  torch.set_num_threads(1)  # two shared cores: far faster for models this small
  yield
  torch.set_num_threads(before)


def test_online_masks_equal_offline_masks_with_grounded_sam2(tmp_path, one_torch_thread):
  from controlvla_jax.objects import grounded_sam2

  dirs = grounded_sam2.save_tiny(tmp_path)
  parser = argparse.ArgumentParser()
  tracker_lib.add_arguments(parser)
  make = tracker_lib.from_args(
    parser.parse_args(
      [
        "--segmenter-provider",
        "grounded_sam2",
        "--detector",
        dirs[0],
        "--segmenter",
        dirs[1],
        "--box-threshold",
        "0",
      ]
    )
  )
  frames = np.stack([np.roll(np.indices((24, 32, 3)).sum(0) * 9, t, 1) for t in range(6)])
  frames = frames.astype(np.uint8)
  offline = grounded_sam2.GroundedSam2Provider.from_dirs(*dirs, box_threshold=0.0)
  want = offline.masks_for_episode(frames, PROMPT)
  online, other = make(), make()
  assert online.provider is not other.provider  # an episode state each, the models shared
  assert online.provider.segmenter is other.provider.segmenter
  got = [online.update(frames[[max(t - 1, 0), t]], PROMPT)[-1] for t in range(6)]
  np.testing.assert_array_equal(np.stack(got), want)
  assert want.any() and online.frames_tracked == 6
