"""robomimic-style HDF5 files (robomimic, robosuite, LIBERO, MimicGen) as episodes for `convert.py`.

Layout of one file:

  data/                      attrs: env_args (JSON); LIBERO adds problem_info (JSON with
                             "language_instruction")
  data/demo_0/actions        [T, A], e.g. robosuite OSC_POSE: delta xyz (3), delta axis-angle (3),
                             gripper (-1 open .. 1 closed)
  data/demo_0/obs/<key>      [T, ...]: robot0_eef_pos [T, 3], robot0_eef_quat [T, 4] (x, y, z, w),
                             robot0_gripper_qpos [T, 2], agentview_image and
                             robot0_eye_in_hand_image uint8 [T, H, W, 3], ...
  data/demo_1/...            demos in the order of their number (demo_2 before demo_10)
  mask/<filter>              optional: names of the demos in a subset (train, valid, 20_percent)

Keys are named as `actions`, `obs/<key>` (any dataset under a demo, e.g. `next_obs/<key>`).
Needs h5py (TensorFlow installs it).
"""

from __future__ import annotations

import json
import pathlib
import re
from collections.abc import Iterator

import numpy as np

from controlvla_jax.data.convert import Episode, check_keys
from controlvla_jax.errors import UserError


def _h5py():
  try:
    import h5py
  except ImportError:
    raise UserError("reading HDF5 needs h5py", "pip install h5py") from None
  return h5py


class Robomimic:
  """One robomimic-style HDF5 file; `episodes(keys)` yields its demos with those keys' arrays."""

  def __init__(self, path: str | pathlib.Path, filter_key: str | None = None):
    self.path = pathlib.Path(path)
    if not self.path.is_file():
      raise UserError(f"{self.path} does not exist")
    with _h5py().File(self.path, "r") as f:
      if "data" not in f or not len(f["data"]):
        raise UserError(f"{self.path} has no data/demo_* groups (not a robomimic-style file)")
      demos = sorted(f["data"].keys(), key=lambda d: int(re.sub(r"\D", "", d) or 0))
      if filter_key is not None:
        if f"mask/{filter_key}" not in f:
          have = sorted(f["mask"].keys()) if "mask" in f else []
          raise UserError(
            f"{self.path} has no mask/{filter_key}", f"filters: {', '.join(have) or 'none'}"
          )
        keep = {d.decode() if isinstance(d, bytes) else str(d) for d in f[f"mask/{filter_key}"]}
        demos = [d for d in demos if d in keep]
      if not demos:
        raise UserError(f"{self.path}: mask/{filter_key} names no demo of data/")
      self.demos = demos
      self.instruction = _instruction(dict(f["data"].attrs))
      self.shapes = {}  # key -> (dtype, per-step shape) in the first demo

      def visit(name, obj):  # a non-None return would stop h5py's walk
        if hasattr(obj, "shape"):
          self.shapes[name] = (obj.dtype.str, obj.shape[1:])

      f["data"][demos[0]].visititems(visit)

  def describe(self) -> dict[str, str]:
    return {k: f"{np.dtype(d).name} {list(s)}" for k, (d, s) in sorted(self.shapes.items())}

  def episodes(self, keys: set[str], select: slice | None = None) -> Iterator[Episode]:
    check_keys(keys, self.shapes, f"{self.path} (under data/{self.demos[0]})")
    with _h5py().File(self.path, "r") as f:
      for demo in self.demos[select or slice(None)]:
        arrays = {k: f["data"][demo][k][()] for k in keys}
        yield Episode(f"{self.path.name}/{demo}", arrays, self.instruction)


def _instruction(attrs: dict) -> str:
  for key in ("problem_info", "env_args"):
    raw = attrs.get(key)
    try:
      info = json.loads(raw) if raw is not None else {}
    except (TypeError, ValueError):
      continue
    if isinstance(info, dict) and info.get("language_instruction"):
      return str(info["language_instruction"])
  return ""


def default_mapping(ds: Robomimic) -> tuple[dict[str, str], dict[str, tuple[float, float]]]:
  """(mapping, gripper ranges) for robosuite's key names; keys it lacks are left out."""
  have = ds.shapes
  images = [k for k in have if k.startswith("obs/") and k.endswith("image")]
  wrist = [k for k in images if "eye_in_hand" in k or "wrist" in k] or images[:1]
  mapping, ranges = {}, {}
  if wrist:
    mapping["image"] = wrist[0]
  others = [k for k in images if k not in wrist[:1]]
  if others:
    mapping["exterior_image"] = ([k for k in others if "agentview" in k] or others)[0]
  if "obs/robot0_eef_pos" in have and "obs/robot0_eef_quat" in have:
    mapping["pose"] = "obs/robot0_eef_pos+obs/robot0_eef_quat"
  if "obs/robot0_gripper_qpos" in have:
    # the first finger's joint: 0.04 open, 0 closed on robosuite's Panda gripper
    mapping["gripper"], ranges["gripper"] = "obs/robot0_gripper_qpos[0]", (0.04, 0.0)
  if "actions" in have:
    mapping["gripper_command"], ranges["gripper_command"] = "actions[-1]", (-1.0, 1.0)
  return mapping, ranges
