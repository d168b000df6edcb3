"""Object masks for a live robot: one tracker per server connection, prompted by object names.

A robot without a segmenter sends `object_prompt` (one object name per mask channel, in order)
with its frames instead of `object_masks`; the server keeps one `PromptTracker` per connection.
A tracker starts an episode (detection + segmentation of the window's newest frame) on its first
request, when a request says `episode_start`, and when the prompt or the frame size changes;
every later frame is propagated. Requests carry overlapping windows of T_o frames, so frames are
recognized by their pixels: a frame the tracker has already seen gets its masks again, and only
new frames are tracked, oldest first. Frames of an episode's first window older than the prompted
one take its masks, as a broker repeats the first frame at an episode's start.

The tracker is not thread-safe: the server runs every tracker in its one inference thread.
"""

from __future__ import annotations

import argparse
import collections
from collections.abc import Callable, Sequence

import numpy as np

from controlvla_jax.objects import masks as masks_lib


class PromptTracker:
  """Masks of a stream of overlapping frame windows (see the module docstring).

  Args:
    provider: a MaskProvider of its own (providers keep one episode's state).
    remember: recent (frame, masks) pairs kept for recognizing frames seen before.
  """

  def __init__(self, provider: masks_lib.MaskProvider, remember: int = 8):
    self.provider = provider
    self.prompt: tuple[str, ...] | None = None
    self.frames_tracked = 0  # in the current episode
    self._recent: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque(
      maxlen=remember
    )

  def update(
    self, frames: np.ndarray, prompt: Sequence[str], episode_start: bool = False
  ) -> np.ndarray:
    """uint8 [T, N, H, W] masks for frames uint8 [T, H, W, 3] (oldest first), N = len(prompt)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or not len(frames):
      raise ValueError(f"frames must be [T, H, W, 3] with T > 0, got {frames.shape}")
    size = frames.shape[1:3]
    if (
      episode_start
      or self.prompt != tuple(prompt)
      or not self._recent
      or self._recent[-1][0].shape[:2] != size
    ):
      self._start(frames[-1], tuple(prompt))
    last = self._recent[-1][0]
    newest_seen = max((i for i, f in enumerate(frames) if np.array_equal(f, last)), default=-1)
    out: list[np.ndarray | None] = []
    for i, frame in enumerate(frames):  # frames after the last tracked one are new, in order
      m = self._seen(frame)
      out.append(self._track(frame) if m is None and i > newest_seen else m)
    for i in range(len(frames) - 2, -1, -1):  # older frames not remembered: the next one's masks
      out[i] = out[i + 1] if out[i] is None else out[i]
    return np.stack(out)

  def _start(self, frame: np.ndarray, prompt: tuple[str, ...]) -> None:
    self.provider.start(frame, list(prompt))
    self.prompt, self.frames_tracked = prompt, 0
    self._recent.clear()
    self._track(frame)

  def _track(self, frame: np.ndarray) -> np.ndarray:
    m = masks_lib.check_masks(self.provider.track(frame), len(self.prompt), frame.shape[:2])
    self._recent.append((frame.copy(), m))
    self.frames_tracked += 1
    return m

  def _seen(self, frame: np.ndarray) -> np.ndarray | None:
    for f, m in reversed(self._recent):
      if np.array_equal(f, frame):
        return m
    return None


def grounded_sam2_factory(
  detector_dir: str, segmenter_dir: str, **kwargs
) -> Callable[[], PromptTracker]:
  """Loads GroundingDINO + SAM2 once; each call gives a tracker of its own over those models."""
  from controlvla_jax.objects import grounded_sam2  # torch and transformers load here only

  base = grounded_sam2.GroundedSam2Provider.from_dirs(detector_dir, segmenter_dir, **kwargs)
  return lambda: PromptTracker(base.spawn())


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """The `controlvla serve` options that let requests carry `object_prompt`."""
  parser.add_argument(
    "--segmenter-provider",
    choices=["grounded_sam2"],
    help="segment requests that send object_prompt instead of object_masks",
  )
  add_model_arguments(parser)


def add_model_arguments(parser: argparse.ArgumentParser, scope: str = "") -> None:
  """--detector, --segmenter, --box-threshold: the Grounding DINO + SAM2 models of
  `controlvla serve --segmenter-provider` and of `controlvla masks` (`scope` opens each help)."""
  parser.add_argument("--detector", help=f"{scope}local Grounding DINO model directory")
  parser.add_argument("--segmenter", help=f"{scope}local SAM2 video model directory")
  parser.add_argument(
    "--box-threshold",
    type=float,
    default=0.3,
    help=f"{scope}least Grounding DINO score of an object's first-frame box",
  )


def from_args(args: argparse.Namespace) -> Callable[[], PromptTracker] | None:
  """The tracker factory the options ask for; None without --segmenter-provider."""
  if args.segmenter_provider is None:
    if args.detector or args.segmenter:
      raise SystemExit("--detector and --segmenter go with --segmenter-provider grounded_sam2")
    return None
  if not (args.detector and args.segmenter):
    raise SystemExit("--segmenter-provider grounded_sam2 needs --detector DIR and --segmenter DIR")
  return grounded_sam2_factory(args.detector, args.segmenter, box_threshold=args.box_threshold)
