"""Pictures of object masks over their frames: for checking masks by eye, in docs and reports.

`draw` tints each object's pixels in its own colour and outlines it; `grid` lays a few frames of an
episode out as raw frames above their overlays, with a legend naming the objects in mask order;
`save_video` writes every frame's overlay as a GIF or MP4.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

# Distinct colours (Sasha Trubetskoy's list), object i gets PALETTE[i % len(PALETTE)].
PALETTE = np.array(
  [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
  ],
  np.uint8,
)


def upscale(image: np.ndarray, scale: int) -> np.ndarray:
  """Nearest-neighbour upscaling of [H, W, ...] by an integer factor."""
  return np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)


def draw(
  frame: np.ndarray, masks: np.ndarray, scale: int = 1, alpha: float = 0.5, outline: bool = True
) -> np.ndarray:
  """Overlays masks on a frame.

  Args:
    frame: uint8 [H, W, 3].
    masks: uint8 [N, H, W] in {0, 1}.
    scale: integer upscaling applied first, so small masks stay visible.
    alpha: weight of the object colour inside its mask.
    outline: also draw each mask's contour (1 px, in its colour, at the upscaled size).

  Returns:
    uint8 [H * scale, W * scale, 3]; pixels outside every mask are the upscaled frame's.
  """
  out = upscale(frame, scale).astype(np.float32)
  for i, mask in enumerate(masks):
    colour = PALETTE[i % len(PALETTE)].astype(np.float32)
    inside = upscale(mask, scale).astype(bool)
    out[inside] = (1 - alpha) * out[inside] + alpha * colour
    if outline and inside.any():
      contours, _ = cv2.findContours(
        inside.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
      )
      edge = cv2.drawContours(np.zeros(inside.shape, np.uint8), contours, -1, 1, 1).astype(bool)
      out[edge & inside] = colour
  return np.round(out).astype(np.uint8)


def pick_frames(length: int, count: int) -> np.ndarray:
  """`count` step indices spread evenly over an episode, first and last included."""
  return np.unique(np.linspace(0, length - 1, min(count, length)).round().astype(int))


def grid(
  frames: np.ndarray,
  masks: np.ndarray,
  names: Sequence[str],
  path: str,
  *,
  count: int = 8,
  scale: int = 4,
  title: str = "",
) -> np.ndarray:
  """Saves a figure of `count` steps (raw frame above overlay) with a legend; returns the steps.

  Args:
    frames: uint8 [T, H, W, 3]; masks: uint8 [T, N, H, W]; names: N object names.
    path: output image (png, jpg, pdf).
  """
  from matplotlib import patches
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  if frames.shape[0] != masks.shape[0] or masks.shape[1] != len(names):
    raise ValueError(f"frames {frames.shape}, masks {masks.shape} and {len(names)} names disagree")
  steps = pick_frames(frames.shape[0], count)
  fig = Figure(figsize=(1.6 * len(steps), 3.8), dpi=120)
  FigureCanvasAgg(fig)
  axes = fig.subplots(2, len(steps), squeeze=False)
  for col, t in enumerate(steps):
    axes[0, col].imshow(upscale(frames[t], scale))
    axes[1, col].imshow(draw(frames[t], masks[t], scale))
    axes[0, col].set_title(f"t={t}", fontsize=8)
    for ax in axes[:, col]:
      ax.set_axis_off()
  handles = [
    patches.Patch(color=PALETTE[i % len(PALETTE)] / 255, label=f"{i}: {n}")
    for i, n in enumerate(names)
  ]
  fig.legend(
    handles=handles, loc="lower center", ncol=max(1, len(names)), fontsize=8, frameon=False
  )
  if title:
    fig.suptitle(title, fontsize=9)
  fig.tight_layout(rect=(0, 0.07, 1, 0.95 if title else 1))
  fig.savefig(path)
  return steps


def save_video(
  frames: np.ndarray, masks: np.ndarray, path: str, fps: int = 10, scale: int = 4
) -> None:
  """Writes the overlay of every step (GIF through Pillow; MP4 needs imageio-ffmpeg)."""
  import imageio.v2 as imageio

  images = [draw(f, m, scale) for f, m in zip(frames, masks, strict=True)]
  if str(path).lower().endswith(".gif"):
    imageio.mimsave(path, images, duration=1000 / fps, loop=0)
  else:
    imageio.mimsave(path, images, fps=fps)
