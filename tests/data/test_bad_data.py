"""Bad data is skipped and counted, never a crash; a missing dataset or schema is one clear error."""

import shutil
import struct

import numpy as np
import pytest

from controlvla_jax.data import droid, pipeline, rlds, writer


def _one_pass(cfg):
  windows, summaries = pipeline.window_stream(cfg, train=False)
  keys = [(w["file_path"], int(w["step"])) for w in windows]
  return keys, summaries[0]


def test_skipped_episodes_are_counted_by_reason(make_cfg):
  keys, s = _one_pass(make_cfg("droid_7d"))
  assert len(keys) == 7 + 5
  for reason in ("empty", "one_step", "non_finite", "not_success"):
    assert s.totals[reason] == 1, reason
  assert s.totals["unreadable"] == 0 and s.totals["episodes_used"] == 2
  assert "2/6 episodes used, 12 windows; skipped 4 episodes" in s.lines[-1]
  assert "not_success 1" in s.lines[-1] and "non_finite 1" in s.lines[-1]


def test_failed_episodes_are_kept_without_success_filtering(make_cfg):
  keys, s = _one_pass(make_cfg("droid_7d", success_only=False))
  assert len(keys) == 7 + 5 + 4 and s.totals["not_success"] == 0


def test_success_rule():
  assert droid.is_success("/droid_raw/1.0.1/AUTOLab/success/2023-07-07/x/trajectory.h5") is True
  assert droid.is_success("/droid_raw/1.0.1/AUTOLab/failure/2023-07-07/x/trajectory.h5") is False
  assert droid.is_success("sim/episode_0003") is None  # says neither: kept
  assert droid.is_success("runs/unsuccessful/ep") is None


def _records(path):
  """(offset, length) of each record of a tfrecord file."""
  data, out, i = path.read_bytes(), [], 0
  while i < len(data):
    (n,) = struct.unpack("<Q", data[i : i + 8])
    out.append((i, 8 + 4 + n + 4))
    i += 8 + 4 + n + 4
  return out


def _copy(fixture_dir, tmp_path):
  shutil.copytree(fixture_dir / "fixture", tmp_path / "fixture")
  (shard,) = (tmp_path / "fixture" / "1.0.1").glob("*.tfrecord*")
  return shard


def _damage(shard, damage: str) -> None:
  records = _records(shard)
  data = bytearray(shard.read_bytes())
  if damage == "flip":  # a bad checksum in the last record (the failure episode)
    start, length = records[-1]
    data[start + 20] ^= 0xFF
  else:  # the file ends inside the static episode's record: it and all later ones are lost
    start, length = records[3]
    data = data[: start + length // 2]
  shard.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_corrupt_records_are_skipped_and_counted(
  fixture_dir, tmp_path, make_cfg, helpers, damage, caplog
):
  """data.bad_shards=skip: the shard's readable records are used, the rest counted, the file
  named once."""
  shard = _copy(fixture_dir, tmp_path)
  _damage(shard, damage)
  keys, s = _one_pass(helpers.build_cfg(tmp_path, "droid_7d", bad_shards="skip"))
  lost = 1 if damage == "flip" else 3
  assert s.totals["unreadable"] == lost
  assert len({k for k in keys if "moving" in k[0]}) == 7
  assert len({k for k in keys if "static" in k[0]}) == (5 if damage == "flip" else 0)
  assert f"unreadable {lost}" in s.lines[-1] and "1 corrupt shards skipped" in s.lines[-1]
  named = [r.getMessage() for r in caplog.records if str(shard) in r.getMessage()]
  assert len(named) == 1 and f"{lost} of its 6 records do not read back" in named[0]


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_corrupt_shard_named(fixture_dir, tmp_path, helpers, damage):
  """The default (data.bad_shards=refuse): the pass stops with one error naming the file."""
  shard = _copy(fixture_dir, tmp_path)
  _damage(shard, damage)
  with pytest.raises(rlds.BadShardError) as e:
    _one_pass(helpers.build_cfg(tmp_path, "droid_7d"))
  lost = 1 if damage == "flip" else 3
  assert e.value.message == (
    f"data shard {shard}: {lost} of its 6 records do not read back (corrupt or truncated)"
  )
  assert "data.bad_shards=skip" in e.value.hint


def test_undecodable_frames_lose_their_windows_only(fixture_dir, tmp_path, helpers):
  tf = rlds.import_tf()
  shard = _copy(fixture_dir, tmp_path)
  records = [r.numpy() for r in tf.data.TFRecordDataset(str(shard))]
  example = tf.train.Example.FromString(records[0])  # the moving episode
  frames = example.features.feature["steps/observation/wrist_image_left"].bytes_list.value
  frames[3] = b"\xff\xd8 not a jpeg"
  records[0] = example.SerializeToString()
  with tf.io.TFRecordWriter(str(shard)) as w:
    for r in records:
      w.write(r)
  cfg = helpers.build_cfg(tmp_path, "droid_7d", batch_size=64)
  with pipeline.make_dataset(
    cfg,
    helpers.wide_stats("droid_7d"),
    helpers.fake_embed(),
    train=False,
    process_index=0,
    process_count=1,
  ) as it:
    n = sum(b.actions.shape[0] for b in it)
  assert n == 12 - 2  # the windows at t=3 and t=4 show frame 3
  assert it.summaries[0].totals["windows_bad_frames"] == 2


def test_missing_dataset_names_what_was_expected(fixture_dir):
  want = (
    r"no TFDS dataset 'droid'.*expected .*droid/<version>/dataset_info.json; it holds \['fixture'\]"
  )
  with pytest.raises(FileNotFoundError, match=want):
    rlds.open_builder("droid", str(fixture_dir))
  with pytest.raises(FileNotFoundError, match="version 9.9.9"):
    rlds.open_builder("fixture:9.9.9", str(fixture_dir))
  with pytest.raises(FileNotFoundError, match="that directory does not exist"):
    rlds.open_builder("droid", str(fixture_dir / "nowhere"))


def test_wrong_schema_names_every_missing_feature(make_cfg):
  import dataclasses

  cfg = make_cfg("droid_7d")
  cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, image_key="wrist_image_right"))
  with pytest.raises(ValueError, match=r"steps/observation/wrist_image_right \(missing\)"):
    pipeline.window_stream(cfg, train=False)
  import tensorflow_datasets as tfds

  features = tfds.features.FeaturesDict(
    {
      "steps": tfds.features.Dataset(
        {
          "observation": {
            "wrist_image_left": tfds.features.Image(shape=(8, 8, 3)),
            "gripper_position": tfds.features.Tensor(shape=(1,), dtype=np.float64),
          },
          "action": tfds.features.Tensor(shape=(8,), dtype=np.float64),
        }
      )
    }
  )
  with pytest.raises(ValueError) as e:
    droid.check_schema(features, "somewhere", "wrist_image_left", num_objects=2)
  for part in (
    "steps/observation/cartesian_position (missing)",
    "steps/language_instruction (missing)",
    "steps/action (shape (8,), expected (7,))",
    "steps/observation/object_masks (missing)",
  ):
    assert part in str(e.value)


def test_a_training_stream_without_usable_episodes_raises(tmp_path, helpers):
  one_step, empty, _, _ = helpers.bad_episodes()
  writer.write_dataset(
    iter([one_step, empty]), str(tmp_path), "fixture", image_shape=(24, 32, 3), num_objects=2
  )
  cfg = helpers.build_cfg(tmp_path, "droid_7d")
  with pipeline.make_dataset(
    cfg,
    helpers.wide_stats("droid_7d"),
    helpers.fake_embed(),
    train=True,
    process_index=0,
    process_count=1,
  ) as it:
    with pytest.raises(Exception, match="no usable windows"):
      next(it)
