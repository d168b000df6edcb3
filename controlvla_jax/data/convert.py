"""Episodes of other formats -> the DROID-schema dataset the pipeline reads, by a field mapping.

A reader (`lerobot.py`, `hdf5.py`, `episode_files.py`) yields each episode as arrays under its
own key names, stacked over its T steps. A mapping names, for each field below, the key (or keys)
it comes from; the field is then converted to DROID's layout and written through `writer.py`:

  image            uint8 [T, H, W, 3]  the policy's camera, RGB      -> observation/wrist_image_left
  exterior_image   uint8 [T, h, w, 3]  optional second camera        -> observation/exterior_image_1_left
  pose             [T, 6 | 7]          end-effector xyz (m) + rotation (`rotation`)
                                                                     -> observation/cartesian_position
  gripper          [T]                 gripper state                 -> observation/gripper_position
  target_pose      [T, 6 | 7]          optional commanded pose (default: the next observed pose)
                                                                     -> action_dict/cartesian_position
  gripper_command  [T]                 optional (default: gripper)   -> action_dict/gripper_position
  object_masks     uint8 [T, N, H, W]  optional masks you already have -> observation/object_masks

A source is `KEY`, `KEY[i]`, `KEY[i:j]` (a slice of the last axis), or several joined by `+`
(concatenated): `pose=obs/robot0_eef_pos+obs/robot0_eef_quat`. Rotations are converted to DROID's
extrinsic XYZ Euler angles with data/actions.py's functions; grippers are rescaled so that the
`ranges` value for open maps to 0 and for closed to 1 (DROID's convention).
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from collections.abc import Iterable, Mapping

import numpy as np

from controlvla_jax.data import actions
from controlvla_jax.errors import UserError

FIELDS = (
  "image",
  "exterior_image",
  "pose",
  "gripper",
  "target_pose",
  "gripper_command",
  "object_masks",
)
REQUIRED = ("image", "pose", "gripper")
# rotation -> numbers after xyz in a pose
ROTATIONS = {"euler_xyz": 3, "axis_angle": 3, "quat_xyzw": 4, "quat_wxyz": 4}
_SOURCE = re.compile(r"^(?P<key>[^\[\]]+?)(\[(?P<a>-?\d*)(?P<colon>:)?(?P<b>-?\d*)\])?$")


@dataclasses.dataclass(frozen=True)
class Episode:
  """One episode as a reader gives it: arrays by the reader's key names, stacked over T."""

  source: str  # where it came from (file, episode index): stored as episode_metadata/file_path
  arrays: Mapping[str, np.ndarray]
  instruction: str = ""


def check_keys(keys: Iterable[str], available: Iterable[str], where: str) -> None:
  """Refuses, in one line naming what `where` does hold, keys a reader was asked for and lacks."""
  available = sorted(available)
  unknown = sorted(set(keys) - set(available))
  if unknown:
    raise UserError(f"{where} has no {', '.join(unknown)}", f"it has {', '.join(available)}")


def parse_map(items: Iterable[str]) -> dict[str, str]:
  """["pose=observation.state[0:6]", ...] -> {"pose": "observation.state[0:6]"}, checked."""
  out = {}
  for item in items:
    field, sep, source = item.partition("=")
    field, source = field.strip(), source.strip()
    if not sep or field not in FIELDS or not source:
      raise UserError(
        f"--map {item!r}: expected FIELD=KEY with FIELD one of {', '.join(FIELDS)}",
        "e.g. --map pose=observation.state[0:6] gripper=observation.state[6]",
      )
    for part in source.split("+"):
      if not _SOURCE.match(part.strip()):
        raise UserError(f"--map {item!r}: {part!r} is not KEY, KEY[i] or KEY[i:j]")
    out[field] = source
  return out


def parse_ranges(items: Iterable[str]) -> dict[str, tuple[float, float]]:
  """["gripper=0.04,0"] -> {"gripper": (0.04, 0.0)}: the open and the closed value."""
  out = {}
  for item in items:
    field, _, values = item.partition("=")
    try:
      lo, hi = (float(v) for v in values.split(","))
    except ValueError:
      raise UserError(
        f"--range {item!r}: expected FIELD=OPEN,CLOSED", "e.g. --range gripper_command=-1,1"
      ) from None
    if field not in ("gripper", "gripper_command") or lo == hi:
      raise UserError(f"--range {item!r}: only gripper and gripper_command, with OPEN != CLOSED")
    out[field] = (lo, hi)
  return out


def source_keys(source: str) -> list[str]:
  return [_SOURCE.match(p.strip())["key"] for p in source.split("+")]


def select(arrays: Mapping[str, np.ndarray], source: str, where: str) -> np.ndarray:
  """The array a source names: keys sliced on their last axis and concatenated."""
  parts = []
  for part in source.split("+"):
    m = _SOURCE.match(part.strip())
    key = m["key"]
    if key not in arrays:
      raise UserError(f"{where}: no key {key!r}; it has {', '.join(sorted(arrays))}")
    x = np.asarray(arrays[key])
    if m["colon"]:
      x = x[..., slice(int(m["a"]) if m["a"] else None, int(m["b"]) if m["b"] else None)]
    elif m["a"]:
      x = x[..., int(m["a"])]
    parts.append(x.reshape(len(x), -1) if len(source.split("+")) > 1 else x)
  return np.concatenate(parts, -1) if len(parts) > 1 else parts[0]


def pose_to_droid(pose_TxD: np.ndarray, rotation: str, where: str = "pose") -> np.ndarray:
  """[T, 3 + k] xyz + rotation -> [T, 6] xyz + extrinsic XYZ Euler (DROID's cartesian_position)."""
  pose = np.asarray(pose_TxD, np.float64)
  k = ROTATIONS[rotation]
  if pose.ndim != 2 or pose.shape[1] != 3 + k:
    raise UserError(
      f"{where} has shape {pose.shape}; --rotation {rotation} needs [T, {3 + k}] (xyz + rotation)",
      "pick the pose's numbers with --map pose=KEY[i:j], or set --rotation",
    )
  xyz, rot = pose[:, :3], pose[:, 3:]
  if rotation == "euler_xyz":
    return pose
  if rotation == "axis_angle":
    R = actions.rotvec_to_matrix(rot)
  else:
    R = quaternion_to_matrix(rot if rotation == "quat_xyzw" else np.roll(rot, -1, axis=-1))
  return np.concatenate([xyz, actions.matrix_to_euler_xyz(R)], -1)


def quaternion_to_matrix(q_Nx4: np.ndarray) -> np.ndarray:
  """[..., 4] unit quaternions (x, y, z, w; normalized here) -> [..., 3, 3]."""
  q = np.asarray(q_Nx4, np.float64)
  x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
  rows = [
    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ]
  return np.stack([np.stack(r, -1) for r in rows], -2)


def _gripper(x: np.ndarray, T: int, rng: tuple[float, float] | None, where: str) -> np.ndarray:
  x = np.asarray(x, np.float64)
  if x.size != T:
    raise UserError(
      f"{where} has shape {x.shape}; one number per step is needed",
      "pick it with --map FIELD=KEY[i]",
    )
  x = x.reshape(T, 1)
  return x if rng is None else (x - rng[0]) / (rng[1] - rng[0])


def _frames(x: np.ndarray, T: int, where: str, size=None) -> np.ndarray:
  x = np.asarray(x)
  if x.ndim != 4 or x.shape[0] != T or x.shape[-1] != 3:
    raise UserError(f"{where} has shape {x.shape}; frames must be [T={T}, H, W, 3]")
  if x.dtype != np.uint8:  # float frames in [0, 1] (HDF5 exports do this)
    x = np.clip(np.rint(x * 255 if x.max(initial=0) <= 1.0 else x), 0, 255).astype(np.uint8)
  if size is not None and tuple(x.shape[1:3]) != tuple(size):
    import cv2

    x = np.stack([cv2.resize(f, (size[1], size[0]), interpolation=cv2.INTER_AREA) for f in x])
  return x


@dataclasses.dataclass(frozen=True)
class Options:
  rotation: str = "euler_xyz"  # how `pose` and `target_pose` hold their rotation (ROTATIONS)
  ranges: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
  instruction: str = ""  # for episodes that carry none
  image_size: tuple[int, int] | None = None  # (H, W) to resize every camera to; None keeps them


def _nearest(masks: np.ndarray, size) -> np.ndarray:
  """uint8 [..., h, w] -> [..., H, W] by nearest neighbour (the frames' size)."""
  h, w = masks.shape[-2:]
  rows = np.arange(size[0]) * h // size[0]
  cols = np.arange(size[1]) * w // size[1]
  return masks[..., rows[:, None], cols[None, :]]


def to_droid(ep: Episode, mapping: Mapping[str, str], opts: Options) -> dict:
  """One reader episode -> DROID's nested layout (what data/writer.py writes)."""
  where = lambda f: f"{ep.source}: {f} ({mapping[f]})"
  get = lambda f: select(ep.arrays, mapping[f], where(f))
  pose = pose_to_droid(get("pose"), opts.rotation, where("pose"))
  T = len(pose)
  image = _frames(get("image"), T, where("image"), opts.image_size)
  obs = {
    "wrist_image_left": image,
    "cartesian_position": pose,
    "gripper_position": _gripper(get("gripper"), T, opts.ranges.get("gripper"), where("gripper")),
  }
  if "target_pose" in mapping:
    target = pose_to_droid(get("target_pose"), opts.rotation, where("target_pose"))
  else:
    target = np.concatenate([pose[1:], pose[-1:]])
  if "gripper_command" in mapping:
    rng = opts.ranges.get("gripper_command")
    command = _gripper(get("gripper_command"), T, rng, where("gripper_command"))
  else:
    command = obs["gripper_position"]
  if "exterior_image" in mapping:  # the writer keeps one size for every camera
    obs["exterior_image_1_left"] = _frames(
      get("exterior_image"), T, where("exterior_image"), image.shape[1:3]
    )
  if "object_masks" in mapping:
    masks = (np.asarray(get("object_masks")) != 0).astype(np.uint8)
    obs["object_masks"] = _nearest(masks, image.shape[1:3])
  steps = {
    "observation": obs,
    "action": np.concatenate([target, command], 1),
    "action_dict": {"cartesian_position": target, "gripper_position": command},
    "language_instruction": ep.instruction or opts.instruction,
  }
  return {"steps": steps, "episode_metadata": {"file_path": ep.source}}


def write(
  episodes: Iterable[Episode],
  mapping: Mapping[str, str],
  opts: Options,
  data_dir: str,
  name: str,
  *,
  description: str = "",
  overwrite: bool = False,
) -> tuple[object, int]:
  """Converts and writes every episode; returns (the dataset's version directory, episodes)."""
  from controlvla_jax.data import writer

  missing = [f for f in REQUIRED if f not in mapping]
  if missing:
    raise UserError(
      f"the mapping has no {', '.join(missing)}", "name the source with --map FIELD=KEY"
    )
  converted = (to_droid(ep, mapping, opts) for ep in episodes)
  first = next(converted, None)
  if first is None:
    raise UserError("the source holds no episode")
  obs = first["steps"]["observation"]
  masks = obs.get("object_masks")
  count = [0]

  def counted():
    for ep in itertools.chain([first], converted):
      count[0] += 1
      yield ep

  out = writer.write_dataset(
    counted(),
    data_dir,
    name,
    image_shape=obs["wrist_image_left"].shape[1:],
    num_objects=0 if masks is None else masks.shape[1],
    mask_shape=None if masks is None else masks.shape[2:],
    description=description,
    overwrite=overwrite,
  )
  return out, count[0]
