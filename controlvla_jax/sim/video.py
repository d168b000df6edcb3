"""Rollout videos: short WebM (VP8) clips through OpenCV, at a capped bitrate.

Every clip under docs/results is paid for by every clone, so clips are small: at `KBPS` a
500-step rollout (25 s at 20 fps, 384x192 after the 3x enlargement) is about 375 KB, where the
GIFs this replaced were 3-6 MB. VP8 in WebM is the codec this OpenCV build writes that browsers
play (its FFmpeg has no H.264 encoder, and MPEG-4 part 2 plays in few browsers). The encoder is
deterministic: the first frame of a clip decodes to the same pixels whatever frames follow
(scripts/first_frames.py relies on it). `.gif` paths still get a GIF (Pillow), for tools that ask.
"""

from __future__ import annotations

import itertools
import pathlib
from collections.abc import Sequence

import numpy as np

SUFFIX = ".webm"  # what rollout videos are written as
KBPS = 120  # the clips' bitrate cap, kbit/s


def write(
  path: str | pathlib.Path,
  frames: Sequence[np.ndarray],
  fps: int = 20,
  scale: int = 3,
  kbps: int = KBPS,
) -> pathlib.Path:
  """Writes uint8 RGB frames [H, W, 3]; small sim frames are enlarged `scale` times (nearest).

  `path` ends in .webm (VP8 at `kbps`) or .gif. Returns the path written.
  """
  path = pathlib.Path(path)
  if path.suffix not in (SUFFIX, ".gif"):
    raise ValueError(f"write videos as {SUFFIX} (or .gif), not {path.suffix!r}")
  if not frames:
    raise ValueError("no frames to write")
  path.parent.mkdir(parents=True, exist_ok=True)
  big = [np.kron(f, np.ones((scale, scale, 1), np.uint8)) if scale > 1 else f for f in frames]
  if path.suffix == ".gif":
    from PIL import Image

    images = [Image.fromarray(f) for f in big]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
  import cv2

  h, w = big[0].shape[:2]
  out = cv2.VideoWriter(
    str(path),
    cv2.CAP_FFMPEG,
    cv2.VideoWriter_fourcc(*"VP80"),
    fps,
    (w, h),
    [cv2.VIDEOWRITER_PROP_BITRATE, kbps * 1000],
  )
  if not out.isOpened():
    raise RuntimeError(f"this OpenCV build cannot write VP8 WebM ({cv2.__version__})")
  for f in big:
    out.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
  out.release()
  return path


def read(path: str | pathlib.Path, limit: int | None = None) -> list[np.ndarray]:
  """The first `limit` (default all) frames of a clip or GIF, uint8 RGB [H, W, 3] each."""
  path = pathlib.Path(path)
  if path.suffix == ".gif":
    from PIL import Image, ImageSequence

    frames = itertools.islice(ImageSequence.Iterator(Image.open(path)), limit)
    return [np.asarray(f.convert("RGB")) for f in frames]
  import cv2

  cap, out = cv2.VideoCapture(str(path)), []
  while limit is None or len(out) < limit:
    ok, frame = cap.read()
    if not ok:
      break
    out.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
  cap.release()
  if not out:
    raise ValueError(f"no frames could be read from {path}")
  return out
