"""LeRobot v3 datasets on disk (parquet frames + MP4 videos) as episodes for `convert.py`.

Layout (LeRobot's codebase_version "v3.0"; several episodes share one file):

  meta/info.json                               fps, features (dtype, shape, names), data_path and
                                               video_path templates
  meta/episodes/chunk-000/file-000.parquet     one row per episode: episode_index, tasks, length,
                                               data/{chunk,file}_index, and per camera
                                               videos/<key>/{chunk_index, file_index,
                                               from_timestamp, to_timestamp}
  meta/tasks.parquet                           task strings and their task_index
  data/chunk-000/file-000.parquet              one row per frame: each feature (list columns for
                                               vectors), timestamp, frame_index, episode_index,
                                               index, task_index
  videos/<key>/chunk-000/file-000.mp4          the camera's frames of consecutive episodes

A frame at `timestamp` t of an episode is the video frame at from_timestamp + t of its file.
Videos are decoded with OpenCV's FFmpeg (AV1, LeRobot's default codec, H.264, MPEG-4), one pass
per file in episode order, so only one episode's frames are held at a time. Features of dtype
"image" (PNG/JPEG bytes in the parquet) are decoded the same way. Needs pyarrow.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Iterator

import numpy as np

from controlvla_jax.data.convert import Episode, check_keys
from controlvla_jax.errors import UserError

BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _pq():
  try:
    import pyarrow.parquet as pq
  except ImportError:
    raise UserError(
      "reading LeRobot datasets needs pyarrow", "pip install 'controlvla-jax[convert]'"
    ) from None
  return pq


class LeRobotV3:
  """A LeRobot v3 dataset folder; `episodes(keys)` yields Episode's with those keys' arrays."""

  def __init__(self, root: str | pathlib.Path):
    self.root = pathlib.Path(root)
    path = self.root / "meta" / "info.json"
    if not path.is_file():
      raise UserError(f"{self.root} is not a LeRobot dataset: it has no meta/info.json")
    self.info = json.loads(path.read_text())
    version = str(self.info.get("codebase_version", "?"))
    if not version.startswith("v3"):
      raise UserError(
        f"{self.root} is a LeRobot {version} dataset; this reader reads v3.0",
        "convert it with LeRobot's convert_dataset_v21_to_v30 first",
      )
    self.fps = float(self.info["fps"])
    self.features = {k: v for k, v in self.info["features"].items() if k not in BOOKKEEPING}
    files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
      raise UserError(f"{self.root} has no meta/episodes/*/*.parquet")
    rows = [r for f in files for r in _pq().read_table(f).to_pylist()]
    self.episode_rows = sorted(rows, key=lambda r: r["episode_index"])
    self._tasks = self._read_tasks()

  def describe(self) -> dict[str, str]:
    """key -> "video [3, 48, 64]" / "float32 [7] (x, y, z, ...)": what a mapping can name."""
    out = {}
    for key, f in self.features.items():
      names = f.get("names")
      if isinstance(names, dict):  # {"motors": [...]} in some datasets
        names = next(iter(names.values()), None)
      text = f"{f['dtype']} {list(f['shape'])}"
      out[key] = text + (f" ({', '.join(map(str, names))})" if isinstance(names, list) else "")
    return out

  def names(self, key: str) -> list[str] | None:
    names = self.features.get(key, {}).get("names")
    if isinstance(names, dict):
      names = next(iter(names.values()), None)
    return [str(n) for n in names] if isinstance(names, list) else None

  def cameras(self) -> list[str]:
    return [k for k, f in self.features.items() if f["dtype"] in ("video", "image")]

  def _read_tasks(self) -> dict[int, str]:
    path = self.root / "meta" / "tasks.parquet"
    if not path.exists():
      return {}
    table = _pq().read_table(path)
    text = [c for c in table.column_names if c != "task_index"]  # the pandas index: the task
    if not text or "task_index" not in table.column_names:
      return {}
    return dict(zip(table["task_index"].to_pylist(), table[text[0]].to_pylist(), strict=True))

  def episodes(self, keys: set[str], select: slice | None = None) -> Iterator[Episode]:
    """The episodes in index order (or the slice `select` of them), with `keys` decoded."""
    check_keys(keys, self.features, f"{self.root}'s features")
    videos = {k: _VideoStream() for k in keys if self.features[k]["dtype"] == "video"}
    table_cache: dict[pathlib.Path, object] = {}
    try:
      for row in self.episode_rows[select or slice(None)]:
        yield self._episode(row, keys, videos, table_cache)
    finally:
      for v in videos.values():
        v.close()

  def _episode(self, row: dict, keys: set[str], videos: dict, cache: dict) -> Episode:
    index = row["episode_index"]
    path = self.root / self.info["data_path"].format(
      chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
    )
    if path not in cache:
      cache.clear()  # episodes of one file are consecutive: keep one file's table
      cache[path] = _pq().read_table(path)
    table = cache[path]
    import pyarrow.compute as pc

    frames = table.filter(pc.equal(table["episode_index"], index))
    if frames.num_rows != row.get("length", frames.num_rows):
      raise UserError(f"{path}: episode {index} has {frames.num_rows} frames, not {row['length']}")
    order = np.argsort(frames["frame_index"].to_numpy(), kind="stable")
    arrays = {}
    for key in keys:
      if key in videos:
        video = self.root / self.info["video_path"].format(
          video_key=key,
          chunk_index=row[f"videos/{key}/chunk_index"],
          file_index=row[f"videos/{key}/file_index"],
        )
        times = row[f"videos/{key}/from_timestamp"] + frames["timestamp"].to_numpy()[order]
        arrays[key] = videos[key].frames(video, times, 0.5 / self.fps)
      elif self.features[key]["dtype"] == "image":
        arrays[key] = np.stack([_decode_image(c) for c in frames[key].to_pylist()])[order]
      else:
        arrays[key] = _numeric(frames[key])[order]
    tasks = row.get("tasks") or []
    task = tasks[0] if tasks else self._tasks.get(int(frames["task_index"][0].as_py()), "")
    return Episode(f"{self.root.name}/episode_{index:06d}", arrays, str(task))


def _numeric(column) -> np.ndarray:
  """A parquet column of numbers or fixed-length lists -> [T] or [T, D]."""
  values = column.to_pylist()
  return np.asarray(values, dtype=np.float64 if not values or _is_float(values) else None)


def _is_float(values) -> bool:
  first = values[0]
  while isinstance(first, list) and first:
    first = first[0]
  return isinstance(first, float)


def _decode_image(cell) -> np.ndarray:
  import cv2

  data = cell["bytes"] if isinstance(cell, dict) else cell
  bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
  return bgr[..., ::-1]


class _VideoStream:
  """Reads one camera's MP4 files front to back; `frames` takes the frames at given times."""

  def __init__(self):
    self._path, self._cap, self._buffer = None, None, []  # buffer: (time, RGB frame) read ahead

  def _open(self, path: pathlib.Path) -> None:
    import cv2

    self.close()
    if not path.is_file():
      raise UserError(f"missing video file {path}")
    self._cap, self._path, self._buffer = cv2.VideoCapture(str(path)), path, []
    if not self._cap.isOpened():
      raise UserError(f"{path}: OpenCV cannot open this video (codec not supported?)")

  def _next(self):
    import cv2

    ok, bgr = self._cap.read()
    if not ok:
      return None
    return self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, bgr[..., ::-1]

  def frames(self, path: pathlib.Path, times: np.ndarray, tolerance: float) -> np.ndarray:
    """uint8 [T, H, W, 3]: for each time (s, increasing), the frame within `tolerance` of it."""
    if path != self._path or (self._buffer and times[0] < self._buffer[0][0] - tolerance):
      self._open(path)  # a new file, or an episode earlier in this one: read it from the start
    out = []
    for t in times:
      while not self._buffer or self._buffer[-1][0] < t - tolerance:
        item = self._next()
        if item is None:
          raise UserError(f"{path} ends before {t:.3f} s (frames up to the episode's end needed)")
        self._buffer = [b for b in self._buffer if b[0] >= t - tolerance] + [item]
      best = min(self._buffer, key=lambda b: abs(b[0] - t))
      if abs(best[0] - t) > tolerance:
        raise UserError(f"{path} has no frame at {t:.3f} s (nearest: {best[0]:.3f} s)")
      out.append(best[1])
    return np.stack(out)

  def close(self) -> None:
    if self._cap is not None:
      self._cap.release()
    self._path, self._cap, self._buffer = None, None, []


_AXES = {"euler_xyz": ("roll", "pitch", "yaw"), "quat_xyzw": ("qx", "qy", "qz", "qw")}


def _token(name: str) -> str:
  """The last word of a feature name: "ee.pos_x" -> "x", "eef_roll" -> "roll"."""
  import re

  return re.split(r"[._\s/-]", name.lower())[-1]


def _indices_source(key: str, idx: list[int]) -> str:
  if idx == list(range(idx[0], idx[0] + len(idx))):
    return f"{key}[{idx[0]}:{idx[-1] + 1}]" if len(idx) > 1 else f"{key}[{idx[0]}]"
  return "+".join(f"{key}[{i}]" for i in idx)


def guess_pose(key: str, names: list[str] | None) -> tuple[str, str] | None:
  """(source, rotation) of an end-effector pose named x, y, z + roll, pitch, yaw or a quaternion."""
  if not names:
    return None
  tokens = [_token(n) for n in names]
  xyz = [tokens.index(a) for a in ("x", "y", "z") if a in tokens]
  if len(xyz) != 3:
    return None
  for rotation, axes in _AXES.items():  # picked in this order, whatever order they are stored in
    if all(a in tokens for a in axes):
      return _indices_source(key, xyz + [tokens.index(a) for a in axes]), rotation
  return None


def guess_gripper(key: str, names: list[str] | None) -> str | None:
  hits = [i for i, n in enumerate(names or []) if "gripper" in n.lower()]
  return f"{key}[{hits[0]}]" if len(hits) == 1 else None


def default_mapping(ds: LeRobotV3) -> tuple[dict[str, str], str | None]:
  """(mapping, rotation) found by name; fields it cannot find are left out (the user maps them)."""
  cams = ds.cameras()
  wrist = [c for c in cams if "wrist" in c.lower()] or cams[:1]
  mapping = {"image": wrist[0]} if wrist else {}
  others = [c for c in cams if c not in wrist[:1]]
  if others:
    mapping["exterior_image"] = others[0]
  rotation = None
  for field, grip, key in (
    ("pose", "gripper", "observation.state"),
    ("target_pose", "gripper_command", "action"),
  ):
    pose = guess_pose(key, ds.names(key)) if key in ds.features else None
    if pose is not None and (rotation is None or pose[1] == rotation):
      mapping[field], rotation = pose
    gripper = guess_gripper(key, ds.names(key)) if key in ds.features else None
    if gripper is not None:
      mapping[grip] = gripper
  return mapping, rotation
