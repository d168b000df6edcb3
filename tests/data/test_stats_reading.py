"""`controlvla stats` reads only the low-dim features, in parallel over files, and agrees with the
windows the model trains on; its file is what `pretrain --stats` takes, and the checkpoint's hash
of it is what the server checks."""

import shutil

import numpy as np

from controlvla_jax.data import frames, normalize, pipeline, rlds, stats


def _cfg(helpers, data_dir, **data):
  return helpers.build_cfg(data_dir, "relative_10d", name="droidlike", **data)


def _garbage_images(src, dst):
  """A copy of the dataset whose every camera frame is bytes no decoder accepts."""
  tf = rlds.import_tf()
  shutil.copytree(src / "droidlike", dst / "droidlike")
  for shard in sorted((dst / "droidlike" / "1.0.1").glob("*.tfrecord*")):
    records = []
    for r in tf.data.TFRecordDataset(str(shard)):
      example = tf.train.Example.FromString(r.numpy())
      for key, feature in example.features.feature.items():
        if key.startswith("steps/observation/") and key.endswith("_left"):
          n = len(feature.bytes_list.value)
          feature.bytes_list.ClearField("value")
          feature.bytes_list.value.extend([b"\xff\xd8 not an image"] * n)
      records.append(example.SerializeToString())
    with tf.io.TFRecordWriter(str(shard)) as w:
      for r in records:
        w.write(r)


def test_stats_decode_no_image(helpers, droidlike_dir, tmp_path, monkeypatch):
  want = stats.compute_stats(_cfg(helpers, droidlike_dir), progress=False)
  _garbage_images(droidlike_dir, tmp_path)

  def no_decoding(*args, **kwargs):
    raise AssertionError("an image was decoded")

  tf = rlds.import_tf()
  import cv2

  for owner, name in (
    (frames, "decode"),
    (cv2, "imdecode"),
    (tf.io, "decode_jpeg"),
    (tf.io, "decode_image"),
    (tf.image, "decode_jpeg"),
    (tf.image, "decode_image"),
  ):
    monkeypatch.setattr(owner, name, no_decoding)
  got = stats.compute_stats(_cfg(helpers, tmp_path), progress=False)
  assert got.to_json() == want.to_json()  # the frames are garbage and nothing noticed
  subset = rlds._subset(rlds.open_builder("droidlike", str(tmp_path)).info.features, stats.LOW_DIM)
  observed = subset["steps"].feature["observation"]
  assert sorted(observed.keys()) == ["cartesian_position", "gripper_position"]  # no camera parsed


def test_stats_in_parallel_match_one_worker_and_the_training_windows(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir, filter_idle=True)
  one = stats.compute_stats(cfg, progress=False, workers=1)
  three = stats.compute_stats(cfg, progress=False, workers=3)
  assert one.to_json() == three.to_json()
  windows, _ = pipeline.window_stream(cfg, train=False)  # what the model trains on (one pass)
  acts, prop = [], []
  for w in windows:
    acts.append(w["actions"][~w["action_is_pad"]])
    prop.append(w["proprio"])  # every frame of the window, pooled (the released normalizer)
  acts, prop = np.concatenate(acts).astype(np.float64), np.concatenate(prop).astype(np.float64)
  for s, x in ((one.actions, acts), (one.proprio, prop)):
    assert s.count == len(x)
    np.testing.assert_allclose(s.mean, x.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(s.max, x.max(0))
    np.testing.assert_array_equal(s.q99, np.percentile(x, 99, axis=0))


def test_merged_accumulators_are_the_whole(helpers):
  r = np.random.default_rng(0)
  x = r.normal(2, 3, (30_000, 3))
  whole, merged = stats.Accumulator(3, reservoir=4000), stats.Accumulator(3, reservoir=4000)
  whole.add(x)
  for part in np.array_split(x, [1000, 13_000, 13_500]):
    acc = stats.Accumulator(3, reservoir=4000, seed=len(part))
    acc.add(part)
    merged.merge(acc)
  assert merged.count == len(x) and len(merged.sample) == 4000
  np.testing.assert_allclose(merged.mean, x.mean(0), rtol=1e-12)
  np.testing.assert_allclose(merged.stats().std, x.std(0), rtol=1e-10)
  np.testing.assert_array_equal(merged.stats().max, x.max(0))
  late = np.isin(merged.sample[:, 0], x[13_500:, 0]).mean()  # that part holds 55% of the rows
  assert abs(late - 16_500 / 30_000) < 0.04
  small = stats.Accumulator(3)
  for part in np.array_split(x[:500], 4):
    acc = stats.Accumulator(3)
    acc.add(part)
    small.merge(acc)
  np.testing.assert_array_equal(small.sample, x[:500])  # below the cap every row is kept


def test_degenerate_dimensions_are_named():
  s = normalize.Stats.from_samples(np.stack([np.arange(5.0), np.full(5, 0.2), np.arange(5.0)], 1))
  got = stats.degenerate_dims(normalize.NormStats(s, s, "droid_7d"))
  assert got == ["actions[1]: range 0 (min 0.2, max 0.2)", "proprio[1]: range 0 (min 0.2, max 0.2)"]


def test_fingerprint_survives_the_file_and_sees_any_change(tmp_path):
  s = normalize.Stats.from_samples(np.random.default_rng(0).normal(size=(50, 7)))
  ns = normalize.NormStats(s, s, "droid_7d")
  ns.save(tmp_path / "s.json")
  assert stats.fingerprint(normalize.NormStats.load(tmp_path / "s.json")) == stats.fingerprint(ns)
  bumped = normalize.Stats(s.mean, s.std, s.q01, s.q99, s.count, s.min, s.max + 1e-9)
  assert stats.fingerprint(normalize.NormStats(bumped, s, "droid_7d")) != stats.fingerprint(ns)


def test_unreadable_records_count_in_the_statistics_summary(
  helpers, droidlike_dir, tmp_path, caplog
):
  shutil.copytree(droidlike_dir / "droidlike", tmp_path / "droidlike")
  shard = sorted((tmp_path / "droidlike" / "1.0.1").glob("*.tfrecord*"))[1]
  shard.write_bytes(shard.read_bytes()[:100])  # the second file's episodes are lost
  got = stats.compute_stats(_cfg(helpers, tmp_path), progress=False)
  full = stats.compute_stats(_cfg(helpers, droidlike_dir), progress=False)
  assert 0 < got.actions.count < full.actions.count
  assert "unreadable" in caplog.text
