"""`controlvla stats` and a training stream on a directory holding `droid` 1.0.1 in full schema."""

import json

import numpy as np
import pytest

from controlvla_jax import cli, config as config_lib
from controlvla_jax.data import normalize, pipeline, writer

T = 6
# Proprio statistics pool every observation frame of every window (as the released normalizer).
T_O = config_lib.ExperimentConfig().model.obs_horizon


def _droid_episode(r, index):
  """Every DROID field given explicitly, at DROID's camera size."""
  cam = lambda: r.integers(0, 255, (T, 180, 320, 3), dtype=np.uint8)
  pose = np.cumsum(r.normal(0, 0.02, (T, 6)), 0)
  grip = r.uniform(0, 1, (T, 1))
  steps = {
    "observation": {
      "wrist_image_left": cam(),
      "exterior_image_1_left": cam(),
      "exterior_image_2_left": cam(),
      "cartesian_position": pose,
      "gripper_position": grip,
      "joint_position": r.normal(size=(T, 7)),
    },
    "action": np.concatenate([pose, grip], 1),
    "action_dict": {
      "cartesian_position": pose,
      "cartesian_velocity": r.normal(size=(T, 6)),
      "gripper_position": grip,
      "gripper_velocity": r.normal(size=(T, 1)),
      "joint_position": r.normal(size=(T, 7)),
      "joint_velocity": r.normal(size=(T, 7)),
    },
    "language_instruction": "",
    "language_instruction_2": "put the marker in the cup",
    "language_instruction_3": "marker into cup",
    "reward": np.arange(T) == T - 1,
    "discount": np.ones(T),
    "is_first": np.arange(T) == 0,
    "is_last": np.arange(T) == T - 1,
    "is_terminal": np.arange(T) == T - 1,
  }
  kind = "success" if index < 2 else "failure"
  meta = {
    "file_path": f"/droid_raw/1.0.1/AUTOLab/{kind}/2023-07-0{index}/trajectory.h5",
    "recording_folderpath": f"/droid_raw/1.0.1/AUTOLab/{kind}/2023-07-0{index}/recordings/MP4",
  }
  return {"steps": steps, "episode_metadata": meta}


@pytest.fixture(scope="module")
def droid_dir(tmp_path_factory):
  root = tmp_path_factory.mktemp("droid_data")
  r = np.random.default_rng(0)
  writer.write_dataset((_droid_episode(r, i) for i in range(3)), str(root), "droid")
  return root


def test_stats_command_reads_droid(droid_dir, tmp_path):
  info = json.loads((droid_dir / "droid" / "1.0.1" / "features.json").read_text())
  assert "object_masks" not in json.dumps(info)
  out = tmp_path / "norm_stats.json"
  assert (
    cli.main(
      [
        "stats",
        "--data-dir",
        str(droid_dir),
        "--dataset",
        "droid",
        "--out",
        str(out),
        "--no-progress",
      ]
    )
    == 0
  )
  stats = normalize.NormStats.load(out)
  assert stats.action_space == "relative_10d" and stats.actions.mean.shape == (10,)
  # The failure episode is filtered out; a window per step, T_o proprio frames each.
  assert stats.proprio.count == 2 * T * T_O
  assert (
    cli.main(
      [
        "stats",
        "--data-dir",
        str(droid_dir),
        "--dataset",
        "droid:1.0.1",
        "--out",
        str(out),
        "--action-space",
        "droid_7d",
        "--set",
        "data.success_only=False",
        "--no-progress",
      ]
    )
    == 0
  )
  stats = normalize.NormStats.load(out)
  assert stats.action_space == "droid_7d" and stats.proprio.count == 3 * T * T_O
  # A quick estimate on a slice, written where training looks by default.
  assert (
    cli.main(
      [
        "stats",
        "--data-dir",
        str(droid_dir),
        "--dataset",
        "droid",
        "--split",
        "train[:1]",
        "--set",
        f"train.workdir={tmp_path / 'run'}",
        "--no-progress",
      ]
    )
    == 0
  )
  assert normalize.NormStats.load(tmp_path / "run" / "norm_stats.json").proprio.count == T * T_O


def test_stats_command_errors_name_the_problem(droid_dir, tmp_path, capsys):
  assert (
    cli.main(
      [
        "stats",
        "--data-dir",
        str(droid_dir),
        "--dataset",
        "droid_100",
        "--out",
        str(tmp_path / "x.json"),
      ]
    )
    == 2
  )
  assert "no dataset 'droid_100'" in capsys.readouterr().err
  assert cli.main(["stats", "--dataset", "droid"]) == 2
  assert "--data-dir and --dataset together" in capsys.readouterr().err


def test_training_stream_reads_droid_at_the_tiny_size(droid_dir, helpers):
  import argparse

  from controlvla_jax import config
  from controlvla_jax.commands import stats as stats_cmd

  parser = argparse.ArgumentParser()
  stats_cmd.add_arguments(parser)
  args = parser.parse_args(
    [
      "--config",
      "tiny",
      "--data-dir",
      str(droid_dir),
      "--dataset",
      "droid",
      "--set",
      "data.batch_size=4",
      "model.text_dim=8",
    ]
  )
  cfg = stats_cmd.resolve_config(args)
  assert cfg.data.datasets == (config.DatasetSpec("droid", str(droid_dir)),)
  from controlvla_jax.data import stats

  with pipeline.make_dataset(
    cfg,
    stats.compute_stats(cfg, progress=False),
    helpers.fake_embed(),
    train=True,
    process_index=0,
    process_count=1,
  ) as it:
    b = next(it)
  s = cfg.model.vision.image_size
  assert b.observation.image.shape == (4, cfg.model.obs_horizon, s, s, 3)
  assert np.abs(b.actions).max() <= 1.0 and b.observation.proprio.shape[-1] == 10
  np.testing.assert_array_equal(
    b.observation.text_embedding[:, 0] > 0, True
  )  # never the empty first text
