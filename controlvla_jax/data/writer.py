"""Writes DROID-schema RLDS datasets (TFDS, tfrecord) from episodes given as NumPy arrays.

The simulator, the demo and the tests all write through here, so every dataset the project makes
has DROID 1.0.1's feature names, shapes and dtypes (plus `observation/object_masks` when masks
exist) and the one reader in `rlds.py` serves them all. Episodes are consumed one at a time from
any iterable; TFDS spills serialized examples to disk, so hundreds of episodes never sit in memory.
Like DROID's own files, float64 features are stored by TFDS in float32 (tf.train.Example's
float_list) and read back as float64 at float32 precision.
"""

from __future__ import annotations

import contextlib
import pathlib
import shutil
import tempfile
from collections.abc import Iterable

import numpy as np

from controlvla_jax.data import droid
from controlvla_jax.errors import UserError


def write_dataset(
  episodes: Iterable[dict],
  data_dir: str,
  name: str,
  *,
  version: str = "1.0.1",
  image_shape=(180, 320, 3),
  num_objects: int = 0,
  mask_shape=None,
  description: str = "",
  overwrite: bool = False,
  num_shards: int | None = None,
) -> pathlib.Path:
  """Writes `episodes` as the TFDS dataset `<data_dir>/<name>/<version>/` (split "train").

  Args:
    episodes: dicts in DROID's nested layout with arrays stacked over time T (see
      `complete_episode`); episode order is kept.
    data_dir: the TFDS data_dir.
    name: dataset name, e.g. "droid" or "sim_pick_place".
    version: TFDS version string.
    image_shape: (H, W, 3) of all three cameras.
    num_objects: N; > 0 adds `observation/object_masks` uint8 [N, *mask_shape].
    mask_shape: (H, W) of the masks; defaults to the image's.
    description: stored in dataset_info.json.
    overwrite: replace an existing dataset at that version instead of raising.
    num_shards: tfrecord files to write (None: TFDS picks by size; DROID has 2048).

  Returns:
    The dataset's version directory.
  """
  from controlvla_jax.data import rlds  # TensorFlow loads only when something is written

  rlds.import_tf()
  import tensorflow_datasets as tfds

  target = pathlib.Path(data_dir) / name / version
  if target.exists() and not overwrite:
    raise FileExistsError(f"dataset already exists at {target}; pass overwrite=True to replace")
  image_shape = tuple(int(s) for s in image_shape)
  mask_shape = tuple(mask_shape or image_shape[:2]) if num_objects else None
  features = droid.feature_spec(image_shape, num_objects, mask_shape)

  def examples():
    for i, ep in enumerate(episodes):
      yield i, complete_episode(ep, image_shape, num_objects, mask_shape)  # int keys keep order

  class _Builder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    VERSION = tfds.core.Version(version)
    # No source file to look for checksums in; TFDS's lookup would also import the optional
    # `importlib_resources` package for a builder defined inside a package.
    code_path = None

    def _info(self):
      return tfds.core.DatasetInfo(
        builder=self, description=description, features=features, disable_shuffling=True
      )

    def _split_generators(self, dl_manager):
      return {"train": self._generate_examples()}

    def _generate_examples(self):
      return examples()

  _Builder.name = name
  config = tfds.download.DownloadConfig(num_shards=num_shards)
  with _all_or_nothing(target):
    builder = _Builder(data_dir=str(data_dir))
    with tempfile.TemporaryDirectory() as downloads:  # keeps TFDS's download folder out of data_dir
      builder.download_and_prepare(download_dir=downloads, download_config=config)
  return pathlib.Path(builder.data_dir)


@contextlib.contextmanager
def _all_or_nothing(target: pathlib.Path):
  """The dataset at `target` is replaced only once the new one is complete: a write that fails
  (a full disk: any OSError) removes what it wrote, puts back what was there and is one
  UserError. (TFDS writes into `<version>.incomplete*` and renames it when done.)"""
  parent = target.parent
  made = [p for p in (parent.parent, parent) if not p.exists()]
  old = target.with_name(target.name + ".replaced")
  if target.exists():
    target.rename(old)
  before = set(parent.glob("*")) if parent.exists() else set()
  try:
    yield
  except OSError as e:
    for p in set(parent.glob("*")) - before - {target}:
      shutil.rmtree(p, ignore_errors=True)
    shutil.rmtree(target, ignore_errors=True)
    if old.exists():
      old.rename(target)
    for p in reversed(made):
      with contextlib.suppress(OSError):
        p.rmdir()  # only if empty
    raise UserError(
      f"could not write the dataset {target}: {e.strerror or e} (errno {e.errno}); "
      f"{'the dataset that was there is kept' if target.exists() else 'nothing was left there'}",
      "free disk space (or fix the file system), then write it again",
    ) from None
  shutil.rmtree(old, ignore_errors=True)


def complete_episode(ep: dict, image_shape, num_objects: int, mask_shape) -> dict:
  """Checks one episode and fills DROID's optional fields, so the schema is always complete.

  Required: steps/observation/{wrist_image_left uint8 [T,H,W,3], cartesian_position [T,6],
  gripper_position [T,1]} and steps/action [T,7]; object_masks [T,N,*mask_shape] when
  num_objects > 0. Everything else defaults to zeros, empty strings or DROID's flags.
  """
  steps, obs = ep["steps"], ep["steps"]["observation"]
  T = len(obs["cartesian_position"])
  last, image = np.arange(T) == T - 1, ((T, *image_shape), np.uint8)
  # field -> (shape, dtype, default; None = required)
  obs_fields = {
    "wrist_image_left": (*image, None),
    "exterior_image_1_left": (*image, 0),
    "exterior_image_2_left": (*image, 0),
    "cartesian_position": ((T, 6), np.float64, None),
    "gripper_position": ((T, 1), np.float64, None),
    "joint_position": ((T, 7), np.float64, 0),
  }
  if num_objects:
    obs_fields["object_masks"] = ((T, num_objects, *mask_shape), np.uint8, None)
  step_fields = {
    "action": ((T, 7), np.float64, None),
    "reward": ((T,), np.float32, last),  # DROID: 1 on the last step of a demo
    "discount": ((T,), np.float32, 1),
    "is_first": ((T,), np.bool_, np.arange(T) == 0),
    "is_last": ((T,), np.bool_, last),
    "is_terminal": ((T,), np.bool_, last),
  }
  dict_fields = {k: ((T, d), np.float64, 0) for k, d in droid.ACTION_DICT_DIMS.items()}
  out = _fill(steps, step_fields, "")
  out["observation"] = _fill(obs, obs_fields, "observation/")
  out["action_dict"] = _fill(steps.get("action_dict", {}), dict_fields, "action_dict/")
  for key in droid.INSTRUCTION_KEYS:
    out[key] = _texts(steps.get(key, ""), T, key)
  meta = ep.get("episode_metadata", {})
  return {"steps": out, "episode_metadata": {k: str(meta.get(k, "")) for k in droid.METADATA_KEYS}}


def _fill(src: dict, fields: dict, prefix: str) -> dict:
  out = {}
  for key, (shape, dtype, default) in fields.items():
    if key in src:
      x = np.asarray(src[key])
    elif default is None:
      raise KeyError(f"episode lacks the required field steps/{prefix}{key}")
    else:
      x = np.full(shape, default, dtype) if np.ndim(default) == 0 else np.asarray(default)
    if x.shape != shape:
      raise ValueError(f"episode field {prefix + key!r} has shape {x.shape}, expected {shape}")
    out[key] = x.astype(dtype, copy=False)
  return out


def _texts(x: str | list[str], T: int, key: str) -> list[str]:
  if isinstance(x, (str, bytes)):
    return [x.decode() if isinstance(x, bytes) else x] * T
  if len(x) != T:
    raise ValueError(f"episode field {key!r} has {len(x)} strings for {T} steps")
  return [str(s) for s in x]
