"""The object-mask provider interface shared by simulation, user files and learned segmenters.

A provider is started once per episode on its first frame with a prompt that names the objects,
then asked for each frame's masks in order. Object identities are fixed by the prompt: channel i
of every mask stack is prompt[i], and an object the provider cannot see gets an all-zero channel
(the policy encodes that as "empty"), never a dropped or reordered channel.

Shapes: frames uint8 [H, W, 3]; masks uint8 [N, H, W] with values in {0, 1}; N = len(prompt).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

# Object names (["puck", "goal"]), boxes float [N, 4] as pixel (x0, y0, x1, y1), or points
# float [N, 2] as pixel (x, y). Which kinds a provider accepts is its own choice; it raises on
# the others.
Prompt = Sequence[str] | np.ndarray


@runtime_checkable
class MaskProvider(Protocol):
  """Per-frame object masks with stable identities (see the module docstring)."""

  def start(self, first_frame: np.ndarray, prompt: Prompt) -> None:
    """Begins an episode: uint8 [H, W, 3] first frame, one prompt entry per object."""

  def track(self, frame: np.ndarray) -> np.ndarray:
    """uint8 [N, H, W] masks of `frame`, the next frame of the episode (the first one included)."""

  def masks_for_episode(self, frames: np.ndarray, prompt: Prompt) -> np.ndarray:
    """uint8 [T, N, H, W] for frames uint8 [T, H, W, 3]; providers that subclass this protocol
    inherit this start-then-track loop and may replace it with a batched one."""
    return masks_for_episode(self, frames, prompt)


def prompt_length(prompt: Prompt) -> int:
  """Number of objects a prompt names."""
  return len(prompt) if not isinstance(prompt, np.ndarray) else int(prompt.shape[0])


def masks_for_episode(provider: MaskProvider, frames: np.ndarray, prompt: Prompt) -> np.ndarray:
  """Runs a provider over a whole episode.

  Args:
    provider: any MaskProvider.
    frames: uint8 [T, H, W, 3].
    prompt: one entry per object (see `Prompt`).

  Returns:
    uint8 [T, N, H, W], channel i being prompt[i] at every step.
  """
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[0] == 0:
    raise ValueError(f"frames must be [T, H, W, 3] with T > 0, got {frames.shape}")
  provider.start(frames[0], prompt)
  n, (h, w) = prompt_length(prompt), frames.shape[1:3]
  out = np.zeros((frames.shape[0], n, h, w), np.uint8)
  for t, frame in enumerate(frames):
    out[t] = check_masks(provider.track(frame), n, (h, w))
  return out


def check_masks(masks: np.ndarray, num_objects: int, size: tuple[int, int]) -> np.ndarray:
  """Validates one step's masks: [N, H, W] of zeros and ones; returns them as uint8."""
  masks = np.asarray(masks)
  if masks.shape != (num_objects, *size):
    raise ValueError(f"expected masks of shape {(num_objects, *size)}, got {masks.shape}")
  if masks.size and masks.max() > 1:
    raise ValueError("masks must hold 0 or 1")
  return masks.astype(np.uint8, copy=False)


def resize_masks(masks: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  """Nearest-neighbour resize of uint8 [..., h, w] masks to [..., H, W]; no-op at the same size."""
  masks = np.asarray(masks)
  h, w = masks.shape[-2:]
  if (h, w) == tuple(size):
    return masks
  rows = (np.arange(size[0]) * h // size[0]).clip(0, h - 1)
  cols = (np.arange(size[1]) * w // size[1]).clip(0, w - 1)
  return masks[..., rows[:, None], cols[None, :]]
