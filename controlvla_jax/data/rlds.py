"""Reads RLDS datasets in DROID's schema (TFDS, tfrecord) into streams of whole episodes.

Each episode comes out in one internal layout, time-major, NumPy, images still JPEG-encoded:
  image [T] bytes (only when a camera is read), pose [T, 6] f64 (cartesian_position),
  gripper [T, 1] f64, action [T, 7] f64, target [T, 6] f64 (action_dict/cartesian_position, the
  commanded pose; zeros where the dataset has no action_dict), instructions [3] bytes (the first
  step's three instructions), file_path bytes, masks [T, N, H, W] uint8 in {0, 1} (only when masks
  are read).
Only the features asked for are parsed: the statistics read no camera at all, training one.

Positions. An episode's `Location` is (epoch, slot, record): the epoch, the place of its file in
that epoch's (seeded) file order, and its index among the readable records of that file's range.
`EpisodeReader.episodes(start)` starts reading at any location, skipping whole files unread, and
closes each pass over the host's files with its bad-data summary line (summary.py).

data_dir may be a local folder or a `gs://bucket/...` URI: paths are joined as strings and listed
through tf.io.gfile, TFDS opens the builder and TFRecordDataset reads the shards through TF's GCS
file system (credentials from the environment, as for any TF job).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from controlvla_jax.data import droid, randomness, summary
from controlvla_jax.errors import UserError

READ_BUFFER = 8 << 20  # bytes of read-ahead per open shard (large reads suit GCS too)


def import_tf():
  """TensorFlow with every GPU hidden from it: here it only reads and decodes, on the host."""
  import tensorflow as tf

  try:
    tf.config.set_visible_devices([], "GPU")
  except RuntimeError as e:  # TF was initialized earlier; then it must not have kept a GPU either
    if tf.config.get_visible_devices("GPU"):
      raise RuntimeError(
        "TensorFlow was initialized with a visible GPU before the input pipeline"
      ) from e
  return tf


def join(base: str, *parts: str) -> str:
  """`base/part/...` as a string: URIs such as gs://bucket/dir keep their `//`."""
  return "/".join([str(base).rstrip("/"), *parts])


def open_builder(name: str, data_dir: str):
  """The TFDS builder of `<data_dir>/<name>/<version>/` (newest version, or `name:version`).

  Raises:
    FileNotFoundError naming the directory that was expected, and what is there instead.
  """
  tf = import_tf()
  import tensorflow_datasets as tfds

  name, _, version = name.partition(":")
  gfile = tf.io.gfile
  root = join(data_dir, name)
  found = [v.rstrip("/") for v in gfile.listdir(root)] if gfile.isdir(root) else []
  found = [
    v
    for v in found
    if tfds.core.Version.is_valid(v)
    and gfile.exists(join(root, v, "dataset_info.json"))
    and (not version or v == version)
  ]
  if not found:
    there = (
      f"it holds {sorted(p.rstrip('/') for p in gfile.listdir(data_dir))}"
      if gfile.isdir(data_dir)
      else "that directory does not exist"
    )
    raise FileNotFoundError(
      f"no TFDS dataset {name!r} (version {version or 'any'}) in {data_dir}: "
      f"expected {root}/<version>/dataset_info.json; {there}"
    )
  return tfds.builder_from_directory(join(root, max(found, key=tfds.core.Version)))


def host_files(builder, split: str, process_index: int, process_count: int) -> tuple[list, int]:
  """This host's disjoint share of `split`: (file instructions, number of episodes)."""
  import tensorflow_datasets as tfds

  splits = builder.info.splits
  try:
    sub = splits[tfds.even_splits(split, n=process_count)[process_index]]
  except (KeyError, ValueError) as e:
    raise ValueError(f"split {split!r} of {builder.data_dir}: {e} (splits: {list(splits)})") from e
  if not sub.num_examples:
    raise ValueError(
      f"process {process_index} of {process_count} gets no episodes of {split!r} "
      f"in {builder.data_dir} ({splits[split].num_examples} in all)"
    )
  return list(sub.file_instructions), int(sub.num_examples)


@dataclasses.dataclass(frozen=True)
class Fields:
  """What to parse: one camera (None: no image at all) and N object masks (0: none)."""

  camera: str | None = "wrist_image_left"
  num_objects: int = 0


class Location(NamedTuple):
  epoch: int
  slot: int  # the file's place in the epoch's file order
  record: int  # the episode's index among the readable records of that file's range


START = Location(0, 0, 0)


class Entry(NamedTuple):
  """One file range to read: where it stands in the stream, and how many readable records of
  it were read before (a resume)."""

  epoch: int
  slot: int
  file: object  # a TFDS file instruction (filename, skip, take, examples_in_shard)
  first_record: int = 0


def episode_dataset(
  builder,
  entries: list[Entry],
  fields: Fields,
  *,
  deterministic: bool = True,
  parse=None,
  files_at_once: int = 1,
  readers: int = 1,
):
  """tf.data of (epoch, slot, record, episode) over the `entries`, in their order.

  Unreadable records (corrupt or truncated tfrecords, undecodable protos) are dropped; a corrupt
  record ends its file, since tfrecords cannot resynchronize. `parse` (a `parser`) is traced
  once and shared by every dataset that is given it; without it, each builds its own.
  files_at_once > 1 opens that many entries at once and takes their records in turn (a fixed
  order), `readers` of them read in parallel.
  """
  tf = import_tf()
  columns = (
    [e.epoch for e in entries],
    [e.slot for e in entries],
    [e.file.filename for e in entries],
    [e.file.skip for e in entries],
    [_take(e.file) for e in entries],
    [e.first_record for e in entries],
  )

  def read(epoch, slot, name, skip, count, first):
    records = tf.data.TFRecordDataset(name, buffer_size=READ_BUFFER).skip(skip).take(count)
    records = records.ignore_errors().skip(first)
    numbers = tf.data.Dataset.range(first, tf.int64.max)
    return tf.data.Dataset.zip((numbers, records)).map(lambda r, x: (epoch, slot, r, x))

  ds = tf.data.Dataset.from_tensor_slices(
    tuple(tf.constant(c, tf.string if i == 2 else tf.int64) for i, c in enumerate(columns))
  )
  parse = parse or parser(builder, fields)
  ds = (
    ds.flat_map(read)
    if files_at_once == 1
    else ds.interleave(
      read, cycle_length=files_at_once, num_parallel_calls=readers, deterministic=True
    )
  )
  ds = ds.map(
    lambda e, k, r, x: (e, k, r, parse(x)),
    deterministic=deterministic,
    num_parallel_calls=tf.data.AUTOTUNE,
  )
  return ds.ignore_errors().prefetch(2)


def parser(builder, fields: Fields):
  """A tf.function: serialized episode -> the internal layout (tf tensors)."""
  tf = import_tf()
  import tensorflow_datasets as tfds

  subset = _subset(builder.info.features, fields)
  mask_feature = (
    subset["steps"].feature["observation"]["object_masks"] if fields.num_objects else None
  )
  decoders = {"steps": tfds.decode.SkipDecoding()}  # stacked [T, ...] tensors, images as bytes

  def parse(serialized):
    ep = subset.deserialize_example(serialized, decoders=decoders)
    steps, obs = ep["steps"], ep["steps"]["observation"]
    first = lambda k: tf.concat([steps[k][:1], [""]], 0)[0] if k in steps else tf.constant("")
    pose = obs["cartesian_position"]
    out = {
      "pose": pose,
      "gripper": obs["gripper_position"],
      "action": steps["action"],
      "target": steps["action_dict"]["cartesian_position"]
      if "action_dict" in steps
      else tf.zeros_like(pose),
      "instructions": tf.stack([first(k) for k in droid.INSTRUCTION_KEYS]),
      "file_path": ep.get("episode_metadata", {}).get("file_path", tf.constant("")),
    }
    if fields.camera:
      out["image"] = obs[fields.camera]
    if fields.num_objects:
      masks = obs["object_masks"]  # bytes per step where the feature is stored zlib/bytes-encoded
      if masks.dtype == tf.string:
        masks = mask_feature.decode_batch_example(masks)
      out["masks"] = tf.cast(tf.not_equal(masks, 0), tf.uint8)  # any dtype, any "on" value -> 1
    return out

  return tf.function(parse, input_signature=[tf.TensorSpec([], tf.string)])


def _subset(features, fields: Fields):
  """The part of the dataset's FeaturesDict to parse (parsing skips the rest of each record)."""
  import tensorflow_datasets as tfds

  steps = features["steps"].feature
  obs_keys = ["cartesian_position", "gripper_position"] + ([fields.camera] if fields.camera else [])
  obs_keys += ["object_masks"] if fields.num_objects else []
  sub = {
    "observation": tfds.features.FeaturesDict({k: steps["observation"][k] for k in obs_keys}),
    "action": steps["action"],
    **{k: steps[k] for k in droid.INSTRUCTION_KEYS if k in steps},
  }
  if "action_dict" in steps and "cartesian_position" in steps["action_dict"]:
    sub["action_dict"] = tfds.features.FeaturesDict(
      {"cartesian_position": steps["action_dict"]["cartesian_position"]}
    )
  out = {"steps": tfds.features.Dataset(sub)}
  meta = features["episode_metadata"] if "episode_metadata" in features else {}
  if "file_path" in meta:
    out["episode_metadata"] = tfds.features.FeaturesDict({"file_path": meta["file_path"]})
  return tfds.features.FeaturesDict(out)


def read_episodes(builder, files: list, fields: Fields) -> Iterator[dict]:
  """One pass over `files` in their order: episode dicts in the internal layout (NumPy)."""
  entries = [Entry(0, k, f) for k, f in enumerate(files)]
  for *_, ep in episode_dataset(builder, entries, fields).as_numpy_iterator():
    yield ep


class EpisodeReader:
  """One dataset's episodes on one host, pass after pass, from any Location.

  Passes are read several at a time through one tf.data iterator (a few-shot dataset is read
  hundreds of times), and each is closed with its summary line once its last episode is out.

  Args:
    builder, files: the dataset and this host's file instructions (host_files).
    fields: what to parse.
    counts: the dataset's Summary.
    key: (seed, host, source) of the seeded file order (randomness.SHARDS).
    shuffle: a seeded file order per epoch (training); else the files' own order.
    repeat: pass after pass forever (training); else one pass.
    bad_shards: a file range that hands out fewer records than it holds (a corrupt or truncated
      tfrecord, an undecodable record): "refuse" raises `BadShardError` naming the file, "skip"
      warns once naming it and counts it in the summary (data.bad_shards).
  """

  def __init__(
    self,
    builder,
    files: list,
    fields: Fields,
    counts: summary.Summary,
    *,
    key: tuple[int, int, int],
    shuffle: bool,
    repeat: bool,
    deterministic: bool = True,
    bad_shards: str = "refuse",
  ):
    self.builder, self.files, self.fields, self.counts = builder, files, fields, counts
    self.bad_shards = bad_shards
    self.key, self.shuffle, self.repeat, self.deterministic = key, shuffle, repeat, deterministic
    self.epochs_per_read = max(1, -(-512 // len(files))) if repeat else 1
    self.parse = parser(builder, fields)

  def order(self, epoch: int) -> np.ndarray:
    """slot -> index into `files` for one epoch."""
    if not self.shuffle:
      return np.arange(len(self.files))
    seed, host, source = self.key
    return randomness.generator(seed, randomness.SHARDS, host, source, epoch).permutation(
      len(self.files)
    )

  def episodes(self, start: Location = START) -> Iterator[tuple[Location, dict]]:
    first, open_epoch = start, start.epoch
    while True:
      epochs = range(first.epoch, first.epoch + self.epochs_per_read)
      entries = self._entries(epochs, first)
      ds = episode_dataset(
        self.builder, entries, self.fields, deterministic=self.deterministic, parse=self.parse
      )
      audit = ShardAudit(entries, self._bad_shard)
      for e, k, r, ep in ds.as_numpy_iterator():
        audit.record(int(e), int(k), ordered=self.deterministic)
        for closed in range(open_epoch, int(e)):
          self._close(closed, start)
        open_epoch = int(e)
        yield Location(int(e), int(k), int(r)), ep
      audit.finish()
      for closed in range(open_epoch, epochs[-1] + 1):  # passes with nothing left to read, too
        self._close(closed, start)
      if not self.repeat:
        return
      first, open_epoch = Location(epochs[-1] + 1, 0, 0), epochs[-1] + 1

  def _entries(self, epochs: range, first: Location) -> list[Entry]:
    out = []
    for epoch in epochs:
      order = self.order(epoch)
      begin = first.slot if epoch == first.epoch else 0
      out += [
        Entry(epoch, k, self.files[order[k]], first.record if (epoch, k) == first[:2] else 0)
        for k in range(begin, len(order))
      ]
    return out

  def _bad_shard(self, entry: Entry, missing: int) -> None:
    name, total = entry.file.filename, _take(entry.file)
    what = f"{name}: {missing} of its {total} records do not read back (corrupt or truncated)"
    if self.bad_shards != "skip":
      raise BadShardError(
        f"data shard {what}",
        "replace the file, or set data.bad_shards=skip to train without its unreadable records",
      )
    self.counts.bad_shard(name, what)

  def _close(self, epoch: int, start: Location) -> None:
    partial = epoch == start.epoch and start[1:] != (0, 0)  # a resume entered it half way
    line = self.counts.end_pass(epoch, partial=partial)
    if not partial and not self.counts.pass_windows:  # else a training stream spins forever
      raise ValueError(f"no usable windows: {line}")


class BadShardError(UserError):
  """A shard that does not read back whole, under data.bad_shards="refuse"."""


def _take(f) -> int:
  return f.take if f.take >= 0 else f.examples_in_shard - f.skip


class ShardAudit:
  """Counts the records each entry hands out and reports every entry that came out short.

  In a deterministic stream the entries come out in order, so an entry is checked as soon as a
  later one appears; otherwise (records of neighbouring files may interleave) at the end.
  """

  def __init__(self, entries: list[Entry], report):
    self.entries, self.report = entries, report
    self.index = {(e.epoch, e.slot): i for i, e in enumerate(entries)}
    self.got = [0] * len(entries)
    self.checked = 0  # entries before this one are checked

  def record(self, epoch: int, slot: int, ordered: bool) -> None:
    i = self.index[(epoch, slot)]
    self.got[i] += 1
    if ordered:
      self._check_until(i)

  def finish(self) -> None:
    self._check_until(len(self.entries))

  def _check_until(self, stop: int) -> None:
    for j in range(self.checked, stop):
      e = self.entries[j]
      missing = _take(e.file) - e.first_record - self.got[j]
      if missing > 0:
        self.report(e, missing)
    self.checked = max(self.checked, stop)
