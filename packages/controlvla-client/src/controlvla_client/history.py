"""The observation history a chunk broker keeps: frames `stride` control steps apart."""

from __future__ import annotations

import collections
from typing import Any

import numpy as np


class FrameHistory:
  """The last (T_o - 1) * stride + 1 frames of an episode, and its first proprio.

  Args:
    obs_horizon: T_o, frames per request.
    stride: control steps between the frames of a request (the metadata's `frame_stride`).
    needs_start: the policy reads relative proprio: requests carry `proprio_start`, the episode's
      first pose.
  """

  def __init__(self, obs_horizon: int, stride: int = 1, needs_start: bool = False):
    self.obs_horizon, self.stride, self.needs_start = obs_horizon, stride, needs_start
    self.reset()

  def reset(self) -> None:
    self._frames: collections.deque[dict] = collections.deque(
      maxlen=(self.obs_horizon - 1) * self.stride + 1
    )
    self.start: np.ndarray | None = None

  def append(self, frame: dict[str, Any]) -> None:
    self._frames.append(frame)
    if self.start is None:
      self.start = np.asarray(frame["proprio"], np.float32)

  @property
  def latest(self) -> dict[str, Any]:
    return self._frames[-1]

  def observation(self, first: bool = False) -> dict[str, Any]:
    """T_o frames `stride` steps apart, the newest last, stacked oldest first; at an episode's
    start the first frame stands in for the ones before it. With a relative-proprio policy,
    `proprio_start` is the episode's first proprio. Masks are stacked; an `object_prompt` of the
    newest frame is forwarded, with `episode_start` true on the episode's `first` request."""
    history = list(self._frames)
    frames = [
      history[max(len(history) - 1 - self.stride * k, 0)] for k in reversed(range(self.obs_horizon))
    ]
    obs = {
      "image": np.stack([f["image"] for f in frames]),
      "proprio": np.stack([f["proprio"] for f in frames]),
      "instruction": frames[-1]["instruction"],
    }
    if self.needs_start:
      obs["proprio_start"] = self.start
    if "object_masks" in frames[-1]:
      obs["object_masks"] = np.stack([f["object_masks"] for f in frames])
    if "object_prompt" in frames[-1]:
      obs["object_prompt"] = list(frames[-1]["object_prompt"])
      obs["episode_start"] = bool(first)
    return obs
