"""Reads RLDS datasets in DROID's schema (TFDS, tfrecord) into tf.data streams of whole episodes.

Each episode comes out in one internal layout, time-major, with images still JPEG-encoded (they
are decoded per window, after shuffling, so the shuffle buffer holds bytes, not pixels):
  image [T] string, pose [T, 6] f64 (cartesian_position), gripper [T, 1] f64, action [T, 7] f64,
  target [T, 6] f64 (action_dict/cartesian_position, the commanded pose; zeros where the
  dataset has no action_dict),
  instructions [3] string (the first step's three instructions), file_path string,
  masks [T, N, H, W] uint8 (only when masks are read), end bool (the end-of-epoch marker).
Only the features the pipeline needs are parsed, so DROID's two exterior cameras cost no decoding.
"""

from __future__ import annotations

from etils import epath

from controlvla_jax.data import droid


def import_tf():
  """TensorFlow with every GPU hidden from it: here it only reads and decodes, on the host."""
  import tensorflow as tf

  try:
    tf.config.set_visible_devices([], "GPU")
  except RuntimeError as e:  # TF was initialized earlier; then it must not have kept a GPU either
    if tf.config.get_visible_devices("GPU"):
      raise RuntimeError("TensorFlow was initialized with a visible GPU before the input pipeline") from e
  return tf


def open_builder(name: str, data_dir: str):
  """The TFDS builder of `<data_dir>/<name>/<version>/` (newest version, or `name:version`).

  Raises:
    FileNotFoundError naming the directory that was expected, and what is there instead.
  """
  import_tf()
  import tensorflow_datasets as tfds

  name, _, version = name.partition(":")
  base = epath.Path(data_dir)
  root = base / name
  found = [p.name for p in root.iterdir() if (p / "dataset_info.json").exists()
           and tfds.core.Version.is_valid(p.name)] if root.exists() else []
  found = [v for v in found if v == version] if version else found
  if not found:
    there = f"it holds {sorted(p.name for p in base.iterdir())}" if base.exists() else \
        "that directory does not exist"
    raise FileNotFoundError(f"no TFDS dataset {name!r} (version {version or 'any'}) in {data_dir}: "
                            f"expected {root}/<version>/dataset_info.json; {there}")
  return tfds.builder_from_directory(str(root / max(found, key=tfds.core.Version)))


def host_files(builder, split: str, process_index: int, process_count: int) -> tuple[list, int]:
  """This host's disjoint share of `split`: (file instructions, number of episodes)."""
  import tensorflow_datasets as tfds

  splits = builder.info.splits
  try:
    sub = splits[tfds.even_splits(split, n=process_count)[process_index]]
  except (KeyError, ValueError) as e:
    raise ValueError(f"split {split!r} of {builder.data_dir}: {e} (splits: {list(splits)})") from e
  if not sub.num_examples:
    raise ValueError(f"process {process_index} of {process_count} gets no episodes of {split!r} "
                     f"in {builder.data_dir} ({splits[split].num_examples} in all)")
  return list(sub.file_instructions), int(sub.num_examples)


def read_episodes(builder, files: list, *, image_key: str, num_objects: int, train: bool,
                  seed: int):
  """tf.data of this host's episodes in the internal layout, one epoch + an end marker.

  Unreadable records (corrupt or truncated tfrecords, undecodable protos) are dropped here; a
  corrupt record ends its file, since tfrecords cannot resynchronize. The caller counts what is
  missing against the split's episode count.
  """
  tf = import_tf()
  import tensorflow_datasets as tfds

  features = _subset(builder.info.features, image_key, num_objects)
  mask_feature = features["steps"].feature["observation"]["object_masks"] if num_objects else None
  names, skips, takes = zip(*[
      (f.filename, f.skip, f.take if f.take >= 0 else f.examples_in_shard - f.skip) for f in files], strict=True)
  ds = tf.data.Dataset.from_tensor_slices(
      (list(names), tf.constant(skips, tf.int64), tf.constant(takes, tf.int64)))
  if train:
    ds = ds.shuffle(len(names), seed=seed, reshuffle_each_iteration=True)
  read = lambda f, s, t: tf.data.TFRecordDataset(f).skip(s).take(t).ignore_errors()
  ds = ds.interleave(read, cycle_length=min(len(names), 8), num_parallel_calls=tf.data.AUTOTUNE,
                     deterministic=not train)
  decoders = {"steps": tfds.decode.SkipDecoding()}  # stacked [T, ...] tensors, images as bytes

  def parse(serialized):
    ep = features.deserialize_example(serialized, decoders=decoders)
    steps, obs = ep["steps"], ep["steps"]["observation"]
    first = lambda k: tf.concat([steps[k][:1], [""]], 0)[0] if k in steps else tf.constant("")
    pose = obs["cartesian_position"]
    target = steps["action_dict"]["cartesian_position"] if "action_dict" in steps else \
        tf.zeros_like(pose)
    out = {"image": obs[image_key], "pose": pose, "target": target,
           "gripper": obs["gripper_position"], "action": steps["action"],
           "instructions": tf.stack([first(k) for k in droid.INSTRUCTION_KEYS]),
           "file_path": ep.get("episode_metadata", {}).get("file_path", tf.constant("")),
           "end": tf.constant(False)}
    if num_objects:
      masks = obs["object_masks"]  # bytes per step where the feature is stored zlib/bytes-encoded
      if masks.dtype == tf.string:
        masks = mask_feature.decode_batch_example(masks)
      out["masks"] = tf.cast(tf.not_equal(masks, 0), tf.uint8)  # any dtype, any "on" value -> 1
    return out

  ds = ds.map(parse, num_parallel_calls=tf.data.AUTOTUNE, deterministic=not train).ignore_errors()
  return ds.concatenate(tf.data.Dataset.from_tensors(_end_marker(ds.element_spec)))


def _subset(features, image_key: str, num_objects: int):
  """The part of the dataset's FeaturesDict the pipeline reads (parsing skips the rest)."""
  import tensorflow_datasets as tfds

  steps = features["steps"].feature
  obs_keys = [image_key, "cartesian_position", "gripper_position"]
  obs_keys += ["object_masks"] if num_objects else []
  sub = {"observation": tfds.features.FeaturesDict({k: steps["observation"][k] for k in obs_keys}),
         "action": steps["action"], **{k: steps[k] for k in droid.INSTRUCTION_KEYS if k in steps}}
  if "action_dict" in steps and "cartesian_position" in steps["action_dict"]:
    sub["action_dict"] = tfds.features.FeaturesDict(
        {"cartesian_position": steps["action_dict"]["cartesian_position"]})
  out = {"steps": tfds.features.Dataset(sub)}
  meta = features["episode_metadata"] if "episode_metadata" in features else {}
  if "file_path" in meta:
    out["episode_metadata"] = tfds.features.FeaturesDict({"file_path": meta["file_path"]})
  return tfds.features.FeaturesDict(out)


def _end_marker(spec):
  """An empty episode flagged `end`: lets the consumer close the epoch's bad-data summary."""
  tf = import_tf()
  empty = lambda s: tf.zeros([d or 0 for d in s.shape], s.dtype) if s.dtype != tf.string else \
      tf.fill([d or 0 for d in s.shape], "")
  marker = {k: empty(s) for k, s in spec.items()}
  marker["end"] = tf.constant(True)
  return marker


def mix(datasets: list, weights: list[float], *, train: bool, seed: int):
  """Weighted sampling of (infinite) training streams; plain concatenation for one eval pass."""
  tf = import_tf()
  if len(datasets) == 1:
    return datasets[0]
  if not train:
    out = datasets[0]
    for ds in datasets[1:]:
      out = out.concatenate(ds)
    return out
  total = float(sum(weights))
  return tf.data.Dataset.sample_from_datasets(datasets, [w / total for w in weights], seed=seed)
