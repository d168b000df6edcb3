"""Object masks given by the user: one file, or one folder of PNGs, per episode.

Layout of a mask folder (episode i is the dataset's i-th episode, in its train split):

  <root>/objects.json              optional {"names": ["puck", "goal"]}: the channels, in order
  <root>/episode_000000.npz        uint8 [T, N, H, W] under the key "masks" (non-zero = object)
  <root>/episode_000001.npy        the same array as .npy
  <root>/episode_000002/*.png      one label image per step (sorted by file name), DAVIS style:
                                   pixel value k > 0 is object k - 1, 0 is background; palette
                                   ("P") or grayscale PNGs. Labels cannot overlap; without
                                   objects.json, N is the largest label in the episode.

Masks at another resolution than the frames are resized to them (nearest neighbour). Prompts are
object names from objects.json (a subset, in any order) or None for every channel as stored.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Sequence

import numpy as np

from controlvla_jax.objects import masks as masks_lib


def episode_stem(root: pathlib.Path, episode: int) -> pathlib.Path:
  return pathlib.Path(root) / f"episode_{episode:06d}"


def object_names(root: str | pathlib.Path) -> list[str] | None:
  path = pathlib.Path(root) / "objects.json"
  return list(json.loads(path.read_text())["names"]) if path.exists() else None


def episode_sources(root: str | pathlib.Path, episode: int) -> list[pathlib.Path]:
  """The file(s) episode `episode`'s masks are read from (objects.json included); [] if none."""
  stem = episode_stem(root, episode)
  names = [pathlib.Path(root) / "objects.json"]
  for path in (stem.with_suffix(".npz"), stem.with_suffix(".npy")):
    if path.exists():
      return [p for p in names if p.exists()] + [path]
  pngs = sorted(stem.glob("*.png")) if stem.is_dir() else []
  return [p for p in names if p.exists()] + pngs if pngs else []


def missing_episodes(root: str | pathlib.Path, episodes) -> list[int]:
  """The episodes of `episodes` that have no mask file or PNG folder under `root`."""
  return [
    i for i in episodes if not any(p.name != "objects.json" for p in episode_sources(root, i))
  ]


def load_episode(root: str | pathlib.Path, episode: int) -> np.ndarray:
  """uint8 [T, N, H, W] in {0, 1} of one episode, from whichever of the three forms exists."""
  stem = episode_stem(root, episode)
  names = object_names(root)
  if stem.with_suffix(".npz").exists():
    with np.load(stem.with_suffix(".npz")) as f:
      stack = f["masks"]
  elif stem.with_suffix(".npy").exists():
    stack = np.load(stem.with_suffix(".npy"))
  elif stem.is_dir():
    stack = _from_labels(sorted(stem.glob("*.png")), None if names is None else len(names))
  else:
    raise FileNotFoundError(
      f"no masks for episode {episode}: expected {stem}.npz, .npy or a folder of PNGs at {stem}/"
    )
  if stack.ndim != 4 or (names is not None and stack.shape[1] != len(names)):
    raise ValueError(
      f"masks of episode {episode} have shape {stack.shape}; expected [T, N, H, W]"
      + (f" with N = {len(names)} (objects.json)" if names is not None else "")
    )
  return (stack != 0).astype(np.uint8)


def _from_labels(paths: list[pathlib.Path], num_objects: int | None) -> np.ndarray:
  from PIL import Image

  if not paths:
    raise FileNotFoundError("the episode's mask folder holds no PNG files")
  labels = np.stack([np.asarray(Image.open(p)) for p in paths])
  if labels.ndim != 3:
    raise ValueError(f"label PNGs must be single-channel (palette or grayscale): {labels.shape}")
  n = int(labels.max()) if num_objects is None else num_objects
  return (labels[:, None] == np.arange(1, n + 1)[None, :, None, None]).astype(np.uint8)


def save_episode(
  root: str | pathlib.Path, episode: int, masks: np.ndarray, names: Sequence[str] | None = None
) -> pathlib.Path:
  """Writes uint8 [T, N, H, W] masks as `episode_<i>.npz`, and objects.json if names are given."""
  root = pathlib.Path(root)
  root.mkdir(parents=True, exist_ok=True)
  if names is not None:
    if len(names) != masks.shape[1]:
      raise ValueError(f"{len(names)} names for {masks.shape[1]} mask channels")
    old = object_names(root)
    if old is not None and old != list(names):
      raise ValueError(f"{root}/objects.json names {old}, not {list(names)}")
    (root / "objects.json").write_text(json.dumps({"names": list(names)}))
  path = episode_stem(root, episode).with_suffix(".npz")
  np.savez_compressed(path, masks=(np.asarray(masks) != 0).astype(np.uint8))
  return path


class FileMaskProvider(masks_lib.MaskProvider):
  """Replays one episode's stored masks frame by frame (see the module docstring)."""

  def __init__(self, root: str | pathlib.Path, episode: int):
    self.root, self.episode = pathlib.Path(root), episode
    self._masks: np.ndarray | None = None
    self._t = 0

  def _select(self, prompt: Sequence[str] | None, size: tuple[int, int]) -> np.ndarray:
    stack = load_episode(self.root, self.episode)
    if prompt is not None:
      if isinstance(prompt, np.ndarray):
        raise TypeError("FileMaskProvider takes object names (objects.json), not boxes or points")
      names = object_names(self.root)
      if names is None:
        raise ValueError(f"{self.root} has no objects.json to look names up in; pass prompt=None")
      missing = [p for p in prompt if p not in names]
      if missing:
        raise ValueError(f"objects {missing} are not in {self.root}/objects.json ({names})")
      stack = stack[:, [names.index(p) for p in prompt]]
    return masks_lib.resize_masks(stack, size)

  def start(self, first_frame: np.ndarray, prompt: Sequence[str] | None) -> None:
    self._masks, self._t = self._select(prompt, np.shape(first_frame)[:2]), 0

  def track(self, frame: np.ndarray) -> np.ndarray:
    if self._masks is None:
      raise RuntimeError("call start() before track()")
    if self._t >= len(self._masks):
      raise IndexError(f"episode {self.episode} has masks for {len(self._masks)} frames only")
    self._t += 1
    return self._masks[self._t - 1]

  def masks_for_episode(self, frames: np.ndarray, prompt: Sequence[str] | None) -> np.ndarray:
    stack = self._select(prompt, np.shape(frames)[1:3])
    if len(stack) != len(frames):
      raise ValueError(f"episode {self.episode}: {len(stack)} mask frames for {len(frames)} frames")
    return stack
