"""Rollout videos: MP4 through OpenCV where its codec is there, GIF (Pillow) otherwise."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

import numpy as np


def write(
  path: str | pathlib.Path, frames: Sequence[np.ndarray], fps: int = 20, scale: int = 3
) -> pathlib.Path:
  """Writes uint8 RGB frames [H, W, 3]; small sim frames are enlarged `scale` times (nearest)."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  if not frames:
    raise ValueError("no frames to write")
  big = [np.kron(f, np.ones((scale, scale, 1), np.uint8)) if scale > 1 else f for f in frames]
  if path.suffix == ".mp4":
    import cv2

    h, w = big[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if out.isOpened():
      for f in big:
        out.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
      out.release()
      return path
    path = path.with_suffix(".gif")  # no MP4 encoder in this OpenCV build
  from PIL import Image

  images = [Image.fromarray(f) for f in big]
  images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
  return path
