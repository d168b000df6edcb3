"""DROID as its users train on it: idle steps trimmed and counted, one of an episode's three
instructions per window, the camera chosen by data.image_key, and data_dir URIs (gs://) kept
intact by the path logic."""

import collections
import itertools

import numpy as np
import pytest

from controlvla_jax.data import episodes, frames, pipeline, rlds


def _cfg(helpers, droidlike_dir, **data):
  return helpers.build_cfg(droidlike_dir, "relative_10d", name="droidlike", **data)


def _windows(cfg, train=False, count=None):
  """An evaluation pass, or the first `count` windows of a training stream."""
  windows, summaries = pipeline.window_stream(cfg, train=train)
  return list(itertools.islice(windows, count)), summaries[0]


def test_idle_steps_are_trimmed_and_counted(helpers, droidlike_dir):
  kept, s_all = _windows(_cfg(helpers, droidlike_dir))
  trimmed, s = _windows(_cfg(helpers, droidlike_dir, filter_idle=True))
  used = helpers.DROIDLIKE_EPISODES - 1  # the failure is dropped either way
  evens = len([i for i in range(used) if i % 2 == 0])
  assert len(kept) - len(trimmed) == 3 * evens  # 2 still steps at the start, 1 at the end
  assert s.totals["idle_steps"] == 3 * evens and s_all.totals["idle_steps"] == 0
  assert f"{3 * evens} idle steps trimmed" in s.lines[-1]
  by_episode = collections.Counter(w["file_path"] for w in trimmed)
  for i in range(used):
    T = helpers.droidlike_episode(i)["steps"]["action"].shape[0]
    assert by_episode[f"/droid_raw/1.0.1/LAB/success/{i}/trajectory.h5"] == T - (
      3 if i % 2 == 0 else 0
    )


def test_active_range_by_hand():
  pose = np.zeros((6, 6))
  pose[2:, 0] = [0.1, 0.2, 0.3, 0.3]  # still, still, moving 2 -> 3 -> 4, still
  ep = {"pose": pose, "gripper": np.zeros((6, 1)), "action": np.zeros((6, 7))}
  assert episodes.active_range(ep, 1e-3) == (1, 5)  # keeps the step motion starts from and ends at
  still = {**ep, "pose": np.zeros((6, 6))}
  assert episodes.active_range(still, 1e-3) == (0, 0)
  _, reason, _ = episodes.check(
    {**still, "image": np.zeros(6, object), "file_path": ""},
    success_only=False,
    filter_idle=True,
    threshold=1e-3,
  )
  assert reason == "idle"
  grip = {**still, "action": np.zeros((6, 7))}
  grip["action"][3:, 6] = 1.0  # only the commanded gripper moves: that is motion too
  assert episodes.active_range(grip, 1e-3) == (2, 4)


def test_each_window_draws_one_of_its_episodes_instructions(helpers, droidlike_dir):
  windows, _ = _windows(_cfg(helpers, droidlike_dir, shuffle_buffer=1000), train=True, count=400)
  seen = collections.defaultdict(set)
  for w in windows:
    seen[w["file_path"]].add(w["instruction"])
  for path, texts in seen.items():
    i = int(path.split("/")[-2])
    phrasings = {f"put block {i} in the bowl", f"block {i} into the bowl", f"move block {i}"}
    assert texts <= phrasings
    assert len(texts) == (2 if i % 3 == 0 else 3)  # the empty first instruction is never drawn
  evaluation, _ = _windows(_cfg(helpers, droidlike_dir))
  assert {w["instruction"] for w in evaluation if w["file_path"].endswith("/3/trajectory.h5")} == {
    "block 3 into the bowl"
  }  # evaluation: the first non-empty one


@pytest.mark.parametrize(
  "camera, grey",
  [("wrist_image_left", None), ("exterior_image_1_left", 120), ("exterior_image_2_left", 200)],
)
def test_the_camera_is_selectable(helpers, droidlike_dir, camera, grey):
  windows, _ = _windows(_cfg(helpers, droidlike_dir, image_key=camera))
  w = windows[5]
  image = frames.decode(w["image"][-1], 16).astype(float).mean()
  want = grey if grey is not None else 40 + 10 * w["step"]  # the current frame, step t
  assert abs(image - want) < 3


def test_data_dir_uris_keep_their_scheme(droidlike_dir, monkeypatch):
  """gs://bucket/dir is listed and opened as that string; here a local dir stands in for it."""
  tf = rlds.import_tf()
  import tensorflow_datasets as tfds

  assert rlds.join("gs://bucket/data/", "droid", "1.0.1") == "gs://bucket/data/droid/1.0.1"
  local, calls = str(droidlike_dir), []

  def through(fn):
    def wrapped(path, *a):
      calls.append(path)
      return fn(path.replace("gs://bucket/data", local), *a)

    return wrapped

  for name in ("listdir", "isdir", "exists"):
    monkeypatch.setattr(tf.io.gfile, name, through(getattr(tf.io.gfile, name)))
  opened = []
  real = tfds.builder_from_directory
  monkeypatch.setattr(
    tfds,
    "builder_from_directory",
    lambda d: opened.append(d) or real(d.replace("gs://bucket/data", local)),
  )
  builder = rlds.open_builder("droidlike", "gs://bucket/data")
  assert opened == ["gs://bucket/data/droidlike/1.0.1"]
  assert all(c.startswith("gs://bucket/data") for c in calls) and builder.info.name == "droidlike"
  with pytest.raises(FileNotFoundError, match=r"expected gs://bucket/data/nothing/<version>"):
    rlds.open_builder("nothing", "gs://bucket/data")
