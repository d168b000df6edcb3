"""Collection end to end: demos -> staging -> the writer's RLDS dataset -> read back with tfds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controlvla_jax.data import rlds
from controlvla_jax.sim import collect, staging, workers

SETTINGS = collect.Settings(image_size=32)
TASK = "pick-place-v3"


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
  out = tmp_path_factory.mktemp("data")
  manifest = collect.collect([TASK], 2, 0, str(out), "pp", SETTINGS, workers=1)
  return out, manifest


def read_back(out, name="pp") -> list[dict]:
  builder = rlds.open_builder(name, str(out))
  episodes = []
  for ep in builder.as_dataset(split="train"):
    steps = list(ep["steps"].as_numpy_iterator())
    stacked = {k: np.stack([s["observation"][k] for s in steps]) for k in steps[0]["observation"]}
    stacked["action"] = np.stack([s["action"] for s in steps])
    stacked["is_last"] = np.array([s["is_last"] for s in steps])
    stacked["instruction"] = steps[0]["language_instruction"].decode()
    stacked["file_path"] = ep["episode_metadata"]["file_path"].numpy().decode()
    episodes.append(stacked)
  return episodes


def test_dataset_reads_back_aligned_with_the_demos(collected):
  out, manifest = collected
  episodes = read_back(out)
  assert len(episodes) == len(manifest["episodes"]) == 2
  for ep, meta in zip(episodes, manifest["episodes"], strict=True):
    demo = staging.load(staging.episode_path(out / "pp.staging", TASK, meta["seed"]))
    t = meta["length"]
    assert ep["object_masks"].shape == (t, 2, 32, 32)
    assert ep["wrist_image_left"].shape == (t, 32, 32, 3)
    np.testing.assert_array_equal(ep["object_masks"], demo.observation["object_masks"])
    np.testing.assert_allclose(ep["action"], demo.action, atol=1e-6)  # TFDS keeps float32 precision
    # JPEG-coded frames, same index as the masks: close to the staged frame t, not to t +- 1.
    diff = np.abs(ep["wrist_image_left"].astype(int) - demo.observation["wrist_image_left"]).mean()
    assert diff < 8
    assert ep["is_last"][-1] and not ep["is_last"][:-1].any()
    assert ep["instruction"] == "pick up the puck and place it at the goal"
    assert ("/success/" in ep["file_path"]) == meta["success"] and meta["success"]
  assert json.loads((out / "pp.collection.json").read_text())["episodes"] == manifest["episodes"]


def test_replaying_a_dataset_episode_gives_its_masks(collected):
  """Masks at step t are those of the state the frame at t shows (seed + recorded targets)."""
  from controlvla_jax.sim import env as env_lib

  out, manifest = collected
  ep, meta = read_back(out)[1], manifest["episodes"][1]
  with env_lib.MetaWorldEnv(TASK, image_size=32) as env:
    obs = env.reset(meta["seed"])
    for t in range(meta["length"]):
      np.testing.assert_array_equal(obs["object_masks"], ep["object_masks"][t], err_msg=f"t={t}")
      obs = env.step_target(ep["action"][t]).obs


def test_collect_resumes_and_checks_settings(collected, capsys):
  out, _ = collected
  stage = out / "pp.staging"
  before = {p: p.stat().st_mtime_ns for p in stage.rglob("*.npz")}
  manifest = collect.collect([TASK], 3, 0, str(out), "pp", SETTINGS, workers=1)
  assert "2 of 3 episodes already staged" in capsys.readouterr().out
  assert all(p.stat().st_mtime_ns == m for p, m in before.items())
  assert [e["seed"] for e in manifest["episodes"]] == [0, 1, 2]
  assert len(read_back(out)) == 3
  with pytest.raises(ValueError, match="other settings"):
    collect.collect([TASK], 3, 0, str(out), "pp", collect.Settings(image_size=48), workers=1)


def test_worker_processes_stage_episodes_and_report_failures(tmp_path):
  import dataclasses

  settings = dataclasses.asdict(collect.Settings(image_size=16, max_steps=6))
  reports = workers.run([(TASK, 7), (TASK, 8)], settings, tmp_path, workers=2)
  assert sorted(r[2] for r in reports) == [7, 8] and all(r[4] == 6 for r in reports)
  assert staging.load(staging.episode_path(tmp_path, TASK, 8)).length == 6
  with pytest.raises(RuntimeError, match="Unknown Meta-World task"):
    workers.run([("no-such-task-v3", 0), (TASK, 9)], settings, tmp_path, workers=2)


def test_digests_name_an_episodes_arrays_and_the_study_names_data_that_differs(
  collected, tmp_path, capsys
):
  import shutil

  from controlvla_jax.studies import datasets, study_config

  out, _ = collected
  path = staging.episode_path(out / "pp.staging", TASK, 0)
  recorded = json.loads((out / "pp.collection.json").read_text())["episodes"]
  assert recorded[0]["digest"] == staging.digest(path)
  with np.load(path) as f:
    arrays = dict(f)
  plain = tmp_path / "plain.npz"
  np.savez(plain, **arrays)  # another file (no compression), the same arrays
  assert staging.digest(plain) == staging.digest(path)

  # A study records its data on the first collection and compares later ones with the record.
  cfg = study_config.StudyConfig(out_dir=str(tmp_path / "study"), results_dir=str(tmp_path / "res"))
  shutil.copytree(out, tmp_path / "study" / "data")
  assert datasets.check_data(cfg) == [] and datasets.data_path(cfg).exists()
  assert datasets.check_data(cfg) == []
  # The same episode recorded one pixel apart (another renderer), in a manifest without digests.
  arrays["observation/wrist_image_left"][3, 5, 5, 0] ^= 1
  np.savez_compressed(staging.episode_path(tmp_path / "study/data/pp.staging", TASK, 0), **arrays)
  manifest = tmp_path / "study/data/pp.collection.json"
  m = json.loads(manifest.read_text())
  m["episodes"] = [{k: v for k, v in e.items() if k != "digest"} for e in m["episodes"]]
  manifest.write_text(json.dumps(m))
  problems = datasets.check_data(cfg)
  assert len(problems) == 1 and f"1 of {len(recorded)} episodes differ" in problems[0]
  assert f"({TASK} seed 0)" in problems[0] and "warning: data pp" in capsys.readouterr().out
  assert json.loads(manifest.read_text())["episodes"][0]["digest"] != recorded[0]["digest"]


def test_random_appearance_is_recorded_per_episode_and_drawn_again_alike(tmp_path):
  """A corpus with `appearance="random"`: each episode its own draw (object hues, table texture,
  lights) recorded in the manifest, a function of its layout seed; the frames change, the
  trajectory does not."""
  import dataclasses

  from controlvla_jax.sim import appearance

  short = dict(image_size=16, max_steps=6)
  canonical = collect.collect(
    [TASK], 2, 0, str(tmp_path), "c", collect.Settings(**short), workers=1
  )
  settings = collect.Settings(**short, appearance="random")
  manifest = collect.collect([TASK], 2, 0, str(tmp_path), "r", settings, workers=1)
  drawn = [appearance.Appearance.from_json(e["appearance"]) for e in manifest["episodes"]]
  assert drawn[0] != drawn[1] and all(d.table.family in appearance.TRAIN_TABLES for d in drawn)
  assert all(e["appearance"] == appearance.CANONICAL.to_json() for e in canonical["episodes"])
  again = appearance.episode_appearance(dataclasses.asdict(settings), 1, len(drawn[1].object_hues))
  assert again == drawn[1]
  for c, r in zip(read_back(tmp_path, "c"), read_back(tmp_path, "r"), strict=True):
    np.testing.assert_array_equal(c["cartesian_position"], r["cartesian_position"])
    assert not np.array_equal(c["wrist_image_left"], r["wrist_image_left"])
