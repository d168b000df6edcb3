"""DROID 1.0.1's schema: the feature spec the writer uses, the check the reader runs, and the
success rule of its episode metadata.

Every dataset the pipeline reads is in this schema (DROID itself, `droid_100`, and what the
project writes); `observation/object_masks` (N x H x W uint8) is the one addition.
"""

from __future__ import annotations

import re

import numpy as np

CAMERAS = ("exterior_image_1_left", "exterior_image_2_left", "wrist_image_left")
ACTION_DICT_DIMS = {
  "cartesian_position": 6,
  "cartesian_velocity": 6,
  "gripper_position": 1,
  "gripper_velocity": 1,
  "joint_position": 7,
  "joint_velocity": 7,
}
METADATA_KEYS = ("file_path", "recording_folderpath")
INSTRUCTION_KEYS = ("language_instruction", "language_instruction_2", "language_instruction_3")
# What the pipeline reads: feature path -> shape of one step (None: any shape, checked elsewhere).
REQUIRED = {
  "steps/observation/cartesian_position": (6,),
  "steps/observation/gripper_position": (1,),
  "steps/action": (7,),
  "steps/language_instruction": (),
}

_FAILURE = re.compile(r"(?<![a-z])(failure|failed|fail)(?![a-z])")
_SUCCESS = re.compile(r"(?<![a-z])success(?![a-z])")


def feature_spec(image_shape=(180, 320, 3), num_objects: int = 0, mask_shape=None):
  """DROID 1.0.1's `tfds.features.FeaturesDict`, plus object masks when num_objects > 0."""
  import tensorflow_datasets as tfds

  f64 = lambda d, doc: tfds.features.Tensor(shape=(d,), dtype=np.float64, doc=doc)
  obs = {
    cam: tfds.features.Image(shape=tuple(image_shape), dtype=np.uint8, encoding_format="jpeg")
    for cam in CAMERAS
  }
  obs.update(
    cartesian_position=f64(6, "end-effector pose: xyz + extrinsic XYZ euler angles"),
    gripper_position=f64(1, "gripper closure in [0, 1]"),
    joint_position=f64(7, "joint angles"),
  )
  if num_objects:
    # zlib: the default int64 upcast makes masks 10x slower to write and read; zlib is 2-3x
    # smaller than raw bytes on disk and still reads faster than the frames decode.
    obs["object_masks"] = tfds.features.Tensor(
      shape=(num_objects, *mask_shape),
      dtype=np.uint8,
      encoding="zlib",
      doc="one {0, 1} mask per task object",
    )
  steps = {
    "observation": tfds.features.FeaturesDict(obs),
    # DROID documents [6x joint velocities, 1x gripper position]; the pipeline only uses the
    # gripper entry (and all 7 for the droid_7d action space), so the wording is kept as is.
    "action": f64(7, "Robot action, consists of [6x joint velocities, 1x gripper position]."),
    "action_dict": tfds.features.FeaturesDict(
      {k: f64(d, f"commanded {k}") for k, d in ACTION_DICT_DIMS.items()}
    ),
    "discount": tfds.features.Scalar(dtype=np.float32),
    "reward": tfds.features.Scalar(dtype=np.float32),
    "is_first": tfds.features.Scalar(dtype=np.bool_),
    "is_last": tfds.features.Scalar(dtype=np.bool_),
    "is_terminal": tfds.features.Scalar(dtype=np.bool_),
    **{k: tfds.features.Text() for k in INSTRUCTION_KEYS},
  }
  return tfds.features.FeaturesDict(
    {
      "steps": tfds.features.Dataset(steps),
      "episode_metadata": tfds.features.FeaturesDict(
        {k: tfds.features.Text() for k in METADATA_KEYS}
      ),
    }
  )


def check_schema(features, where: str, image_key: str, num_objects: int) -> None:
  """Raises one ValueError naming every feature the pipeline needs that `features` lacks.

  Args:
    features: the dataset's `tfds.features.FeaturesDict` (builder.info.features).
    where: the dataset's directory, for the message.
    image_key: the observation camera that feeds the policy.
    num_objects: N masks the policy needs per frame (0: masks are not read).
  """
  problems = schema_problems(_flat_shapes(features), image_key, num_objects)
  if problems:
    raise ValueError(
      f"dataset at {where} is not in DROID's schema as this config needs it: " + "; ".join(problems)
    )


def schema_problems(flat: dict[str, tuple], image_key: str, num_objects: int) -> list[str]:
  """What `check_schema` refuses, from flat shapes ({"steps/action": (7,), ...})."""
  need = dict(REQUIRED, **{f"steps/observation/{image_key}": None})
  if num_objects:
    need["steps/observation/object_masks"] = None
  problems = [f"{k} (missing)" for k in need if k not in flat]
  problems += [
    f"{k} (shape {flat[k]}, expected {s})"
    for k, s in need.items()
    if k in flat and s is not None and tuple(flat[k]) != s
  ]
  masks = flat.get("steps/observation/object_masks")
  if num_objects and masks is not None and (len(masks) != 3 or masks[0] != num_objects):
    problems.append(
      f"steps/observation/object_masks (shape {masks}, expected ({num_objects}, H, W))"
    )
  return problems


def flat_shapes_json(version_dir) -> dict[str, tuple] | None:
  """The flat shapes of a written dataset from its features.json, without TensorFlow (None when
  the file is absent): what fast checks read before anything loads."""
  import json
  import pathlib

  path = pathlib.Path(version_dir) / "features.json"
  if not path.is_file():
    return None
  out: dict[str, tuple] = {}

  def walk(node: dict, prefix: str) -> None:
    if "featuresDict" in node:
      for key, child in node["featuresDict"]["features"].items():
        walk(child, f"{prefix}{key}/")
    elif "sequence" in node:  # a Dataset / Sequence wraps its step dict
      walk(node["sequence"]["feature"], prefix)
    else:
      leaf = next((v for v in node.values() if isinstance(v, dict)), {})
      dims = leaf.get("shape", {}).get("dimensions", [])
      out[prefix[:-1]] = tuple(int(d) for d in dims)

  walk(json.loads(path.read_text()), "")
  return out


def _flat_shapes(features, prefix: str = "") -> dict[str, tuple]:
  """{'steps/observation/cartesian_position': (6,), ...} of a (nested) FeaturesDict."""
  out = {}
  inner = getattr(features, "feature", features)  # a Dataset / Sequence wraps its step dict
  if hasattr(inner, "keys"):
    for key in inner.keys():
      out.update(_flat_shapes(inner[key], f"{prefix}{key}/"))
  else:
    out[prefix[:-1]] = tuple(inner.shape)
  return out


def is_success(file_path: str) -> bool | None:
  """True / False where DROID's file path says success / failure; None where it says neither."""
  path = file_path.lower()
  if _FAILURE.search(path):
    return False
  return True if _SUCCESS.search(path) else None


def episode_problem(ep: dict, success_only: bool) -> str | None:
  """Why an episode (internal layout, NumPy) must be skipped, or None when it is usable."""
  T = len(ep["pose"])
  if T == 0:
    return "empty"
  if T == 1:
    return "one_step"  # no motion to learn, and relative_10d has no next pose
  if (
    len(ep.get("image", ep["pose"])) != T
    or len(ep["action"]) != T
    or len(ep.get("masks", ep["pose"])) != T
  ):
    return "inconsistent_lengths"
  if success_only and is_success(ep["file_path"]) is False:
    return "not_success"
  if not all(np.isfinite(ep[k]).all() for k in ("pose", "gripper", "action")):
    return "non_finite"
  return None


def pick_instruction(instructions, rng: np.random.Generator | None) -> str:
  """One of an episode's non-empty instructions: random with `rng`, else the first; "" if none."""
  texts = [t.decode() if isinstance(t, bytes) else str(t) for t in instructions]
  texts = [t for t in texts if t.strip()]
  if not texts:
    return ""
  return texts[int(rng.integers(len(texts)))] if rng is not None else texts[0]
