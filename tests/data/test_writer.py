"""The writer's datasets read back through plain TFDS with DROID's names, dtypes and defaults."""

import numpy as np
import pytest

from controlvla_jax.data import droid, rlds, writer

DROID_STEP_KEYS = {
  "observation/exterior_image_1_left",
  "observation/exterior_image_2_left",
  "observation/wrist_image_left",
  "observation/cartesian_position",
  "observation/gripper_position",
  "observation/joint_position",
  "action",
  "action_dict/cartesian_position",
  "action_dict/cartesian_velocity",
  "action_dict/gripper_position",
  "action_dict/gripper_velocity",
  "action_dict/joint_position",
  "action_dict/joint_velocity",
  "discount",
  "reward",
  "is_first",
  "is_last",
  "is_terminal",
  "language_instruction",
  "language_instruction_2",
  "language_instruction_3",
}


def _step_keys(features):
  return {k[len("steps/") :] for k in droid._flat_shapes(features) if k.startswith("steps/")}


def test_feature_spec_is_droids():
  plain = droid.feature_spec()
  assert _step_keys(plain) == DROID_STEP_KEYS
  shapes = droid._flat_shapes(plain)
  assert shapes["steps/observation/wrist_image_left"] == (180, 320, 3)
  assert shapes["steps/action_dict/joint_velocity"] == (7,)
  assert (
    shapes["episode_metadata/file_path"] == ()
    and shapes["episode_metadata/recording_folderpath"] == ()
  )
  steps = plain["steps"].feature
  assert steps["observation"]["cartesian_position"].dtype == np.float64
  assert steps["observation"]["wrist_image_left"].encoding_format == "jpeg"
  assert steps["reward"].dtype == np.float32 and steps["is_first"].dtype == np.bool_
  masked = droid.feature_spec((24, 32, 3), 2, (12, 16))
  assert _step_keys(masked) == DROID_STEP_KEYS | {"observation/object_masks"}
  assert droid._flat_shapes(masked)["steps/observation/object_masks"] == (2, 12, 16)


def test_round_trip_through_plain_tfds(fixture_dir, episodes):
  rlds.import_tf()
  import tensorflow_datasets as tfds

  builder = tfds.builder_from_directory(str(fixture_dir / "fixture" / "1.0.1"))
  assert builder.info.splits["train"].num_examples == 6
  ep = next(iter(tfds.as_numpy(builder.as_dataset(split="train"))))  # written order is kept
  steps = list(ep["steps"])  # as_numpy turned the nested steps dataset into an iterable
  src = episodes["moving"]["steps"]
  assert len(steps) == 7
  f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # TFDS keeps float64 in float_list
  np.testing.assert_array_equal(
    np.stack([s["observation"]["cartesian_position"] for s in steps]),
    f32(src["observation"]["cartesian_position"]),
  )
  np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), f32(src["action"]))
  np.testing.assert_array_equal(
    np.stack([s["observation"]["object_masks"] for s in steps]), src["observation"]["object_masks"]
  )
  img = np.stack([s["observation"]["wrist_image_left"] for s in steps]).astype(int)
  assert np.abs(img - src["observation"]["wrist_image_left"]).max() <= 2  # JPEG, flat frames
  assert [s["is_first"] for s in steps] == [True] + [False] * 6
  assert [s["is_last"] for s in steps] == [s["is_terminal"] for s in steps] == [False] * 6 + [True]
  assert [s["reward"] for s in steps] == [0.0] * 6 + [1.0] and all(
    s["discount"] == 1.0 for s in steps
  )
  assert {s["language_instruction_2"] for s in steps} == {b"grab the cup"}
  assert {s["language_instruction_3"] for s in steps} == {b""}
  assert not steps[0]["observation"]["exterior_image_1_left"].any()
  assert not steps[0]["action_dict"]["joint_velocity"].any() and steps[0]["observation"][
    "joint_position"
  ].shape == (7,)
  assert ep["episode_metadata"]["file_path"] == b"lab/success/2024-01-01/moving/trajectory.h5"
  assert ep["episode_metadata"]["recording_folderpath"] == b""


def test_bad_episodes_and_existing_datasets_are_refused(tmp_path, helpers):
  ep = helpers.moving_episode()
  ep["steps"]["action"] = ep["steps"]["action"][:, :6]
  with pytest.raises(ValueError, match=r"'action' has shape \(7, 6\), expected \(7, 7\)"):
    writer.write_dataset([ep], str(tmp_path), "bad", image_shape=(24, 32, 3), num_objects=2)
  ep = helpers.moving_episode()
  ep["steps"]["language_instruction"] = ["a", "b"]
  with pytest.raises(ValueError, match="2 strings for 7 steps"):
    writer.write_dataset([ep], str(tmp_path), "bad2", image_shape=(24, 32, 3), num_objects=2)
  ok = lambda: [helpers.moving_episode()]
  path = writer.write_dataset(ok(), str(tmp_path), "twice", image_shape=(24, 32, 3), num_objects=2)
  assert path == tmp_path / "twice" / "1.0.1" and (path / "dataset_info.json").exists()
  with pytest.raises(FileExistsError, match="overwrite=True"):
    writer.write_dataset(ok(), str(tmp_path), "twice", image_shape=(24, 32, 3), num_objects=2)
  writer.write_dataset(
    ok(), str(tmp_path), "twice", image_shape=(24, 32, 3), num_objects=2, overwrite=True
  )
  assert "downloads" not in {p.name for p in tmp_path.iterdir()}  # TFDS's scratch stays out
  assert not (tmp_path / "bad" / "1.0.1").exists()  # a refused episode leaves no half dataset


def _tree(root):
  return {
    str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
    for p in sorted(root.rglob("*"))
  }


def test_enospc_during_a_dataset_write(tmp_path, helpers, monkeypatch):
  """A full disk after the first record of a shard: what the write made is removed, the dataset
  that was there is kept byte for byte, and the error is one line."""
  import errno
  import os

  import tensorflow_datasets as tfds

  from controlvla_jax.errors import UserError

  eps = lambda: [helpers.moving_episode(), helpers.moving_episode()]
  kw = dict(image_shape=(24, 32, 3), num_objects=2)
  writer.write_dataset(eps(), str(tmp_path), "d", **kw)
  before = _tree(tmp_path)
  adapter = tfds.core.file_adapters.TfRecordFileAdapter
  real = adapter.write_examples.__func__

  def full(cls, path, iterator):
    def first_only():
      for i, x in enumerate(iterator):
        if i == 1:
          raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        yield x

    return real(cls, path, first_only())

  monkeypatch.setattr(adapter, "write_examples", classmethod(full))
  with pytest.raises(UserError) as e:
    writer.write_dataset(eps(), str(tmp_path), "d", overwrite=True, **kw)
  assert "No space left on device" in e.value.message and "is kept" in e.value.message
  assert "\n" not in str(e.value) and _tree(tmp_path) == before
  with pytest.raises(UserError, match="nothing was left there"):
    writer.write_dataset(eps(), str(tmp_path), "new", **kw)
  assert _tree(tmp_path) == before
