"""A folder of episode files (one .npz or .h5 per episode) as episodes for `convert.py`.

Each file holds arrays over the episode's T steps, under these names (the default mapping):
  image               uint8 [T, H, W, 3]   the policy's camera, RGB
  cartesian_position  float [T, 6]         end-effector xyz (m) + extrinsic XYZ Euler angles (rad)
  gripper_position    float [T] or [T, 1]  0 = open .. 1 = closed
optional:
  target_pose         float [T, 6]         the commanded pose (default: the next observed one)
  gripper_command     float [T] or [T, 1]  the commanded gripper (default: gripper_position)
  exterior_image      uint8 [T, H, W, 3]   a second camera
  object_masks        uint8 [T, N, H, W]   masks you already have (else `controlvla masks`)
  instruction         str                  the task in words (default: --instruction)
Files are read in name order; other names can be mapped with `--map`.
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterator

import numpy as np

from controlvla_jax.data.convert import Episode, check_keys
from controlvla_jax.errors import UserError

SUFFIXES = (".npz", ".h5", ".hdf5")
DEFAULT_MAPPING = {
  "image": "image",
  "pose": "cartesian_position",
  "gripper": "gripper_position",
  "target_pose": "target_pose",
  "gripper_command": "gripper_command",
  "exterior_image": "exterior_image",
  "object_masks": "object_masks",
}


def read_file(path: pathlib.Path) -> dict[str, np.ndarray]:
  """The arrays of one episode file, by name (strings as str)."""
  if path.suffix == ".npz":
    with np.load(path) as f:
      return {k: f[k] for k in f.files}
  from controlvla_jax.data.hdf5 import _h5py

  with _h5py().File(path, "r") as f:
    return {k: (f[k].asstr()[()] if f[k].dtype.kind in "OS" else f[k][()]) for k in f.keys()}


class EpisodeFiles:
  """Episode files in a folder (see the module docstring)."""

  def __init__(self, root: str | pathlib.Path):
    self.root = pathlib.Path(root)
    if not self.root.is_dir():
      raise UserError(f"{self.root} is not a folder of episode files")
    self.files = sorted(p for p in self.root.iterdir() if p.suffix in SUFFIXES)
    if not self.files:
      raise UserError(f"no episode files ({', '.join(SUFFIXES)}) in {self.root}")
    first = read_file(self.files[0])
    self.shapes = {k: (v.dtype, v.shape[1:]) for k, v in first.items() if np.ndim(v)}

  def describe(self) -> dict[str, str]:
    return {k: f"{d.name} {list(s)}" for k, (d, s) in sorted(self.shapes.items())}

  def default_mapping(self) -> dict[str, str]:
    return {f: k for f, k in DEFAULT_MAPPING.items() if k in self.shapes}

  def episodes(self, keys: set[str], select: slice | None = None) -> Iterator[Episode]:
    for path in self.files[select or slice(None)]:
      arrays = read_file(path)
      text = str(arrays.pop("instruction", ""))
      check_keys(keys, arrays, str(path))
      yield Episode(path.name, {k: arrays[k] for k in keys}, text)
