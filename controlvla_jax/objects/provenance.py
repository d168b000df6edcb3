"""What a mask dataset's masks were made from: `masks.json` beside its `dataset_info.json`.

`controlvla masks` writes it into the new dataset's version directory:

  {"objects": ["cube", "bowl"],          the channels, in order (channel i is objects[i])
   "provider": "files M", "dataset": "my_demos", "split": "train", "image_key": "wrist_image_left",
   "episodes": [{"episode": 0, "file_path": "...", "digest": "<sha256>"}, ...]}

An episode's digest covers its frames and, for mask files, the bytes of its file (or PNGs), so a
rerun knows which staged masks are still those of their sources. Fine-tuning reads `objects` to
refuse `object_names` that are not the masks' (order included) before anything slow starts.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from collections.abc import Iterable

import numpy as np

from controlvla_jax.errors import UserError

RECORD = "masks.json"


def digest(frames: np.ndarray, files: Iterable[pathlib.Path] = ()) -> str:
  """sha256 of an episode's frames (shape included) and of the bytes of its mask files."""
  h = hashlib.sha256(str(np.shape(frames)).encode())
  h.update(np.ascontiguousarray(frames).tobytes())
  for path in files:
    h.update(path.name.encode())
    h.update(path.read_bytes())
  return h.hexdigest()


def write(version_dir: str | pathlib.Path, record: dict) -> pathlib.Path:
  path = pathlib.Path(version_dir) / RECORD
  path.write_text(json.dumps(record, indent=1))
  return path


def read(version_dir: str | pathlib.Path) -> dict | None:
  """The dataset's record, or None for masks made elsewhere (collect, convert)."""
  path = pathlib.Path(version_dir) / RECORD
  if not path.exists():
    return None
  try:
    record = json.loads(path.read_text())
    return record if isinstance(record.get("objects"), list) else _bad(path)
  except (ValueError, AttributeError):
    return _bad(path)


def _bad(path: pathlib.Path):
  raise UserError(
    f"{path} is not a mask record (cut short or edited?)",
    "write the masks again with `controlvla masks ... --overwrite`",
  )


def check_names(record: dict | None, object_names: Iterable[str], where: str) -> None:
  """Refuses object_names that are not the masks' channels, in order."""
  if record is None or not object_names:
    return
  names, made = list(object_names), list(record["objects"])
  if names != made:
    order = " (the same names in another order)" if sorted(names) == sorted(made) else ""
    raise UserError(
      f"object_names {names} are not the masks' objects: {where} has masks of {made}, "
      f"in this order{order}",
      f'set object_names="{made}", or make the masks again with --objects in the order you want',
    )
