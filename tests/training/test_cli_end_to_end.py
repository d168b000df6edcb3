"""`controlvla pretrain` then `controlvla finetune` from the CLI, on datasets written by the
project's writer (DROID schema; the fine-tuning one with object masks), with the real pipeline
and the real (offline) MiniLM text encoder; the fine-tune takes the pre-training's non-default
model config from --pretrained without repeating it."""

import json

import numpy as np
import pytest
from flax import nnx

from controlvla_jax import cli
from controlvla_jax.data import writer
from controlvla_jax.nnx_utils import path_str
from controlvla_jax.training import checkpoints

S = 32  # stored frame size; the tiny model resizes to 64


def _episodes(n, num_objects, seed, instruction):
  r = np.random.default_rng(seed)
  for i in range(n):
    T = 12 + i
    t = np.arange(T, dtype=np.float64)[:, None]
    pose = np.concatenate(
      [0.3 + 0.01 * t, 0.02 * t, 0.2 - 0.01 * t, np.pi + 0 * t, 0.05 * np.sin(t), 0.1 * t], 1
    )
    frames = r.integers(0, 255, (T, S, S, 3), dtype=np.uint8)
    obs = {
      "wrist_image_left": frames,
      "cartesian_position": pose,
      "gripper_position": (t > T / 2).astype(np.float64),
    }
    if num_objects:
      masks = np.zeros((T, num_objects, S, S), np.uint8)
      masks[:, 0, 4:12, 6:14] = 1
      masks[: T // 2, 1, 20:28, 16:30] = 1  # the second object disappears half way
      obs["object_masks"] = masks
    target = np.concatenate([pose[1:], pose[-1:]])  # the pose commanded at each step
    grip = (t > T / 2).astype(np.float64)
    yield {
      "steps": {
        "observation": obs,
        "action": np.concatenate([target, grip], 1),
        "action_dict": {"cartesian_position": target, "gripper_position": grip},
        "language_instruction": instruction,
      },
      "episode_metadata": {"file_path": f"sim/success/ep{i}/trajectory.h5"},
    }


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  d = tmp_path_factory.mktemp("data")
  writer.write_dataset(_episodes(4, 0, 0, "press the button"), str(d), "pre", image_shape=(S, S, 3))
  writer.write_dataset(
    _episodes(3, 2, 1, "pick up the puck"),
    str(d),
    "few",
    image_shape=(S, S, 3),
    num_objects=2,
    mask_shape=(S, S),
  )
  return d


def _common(workdir, data_dir, name, cache):
  return [
    "--workdir",
    str(workdir),
    "--data-dir",
    str(data_dir),
    "--dataset",
    name,
    "--set",
    "train.steps=4",
    "train.log_every=2",
    "train.checkpoint_every=4",
    "data.batch_size=4",
    "data.shuffle_buffer=64",
    f"data.text_cache_dir={cache}",
  ]


# Non-default model keys of the pre-training: the fine-tune must take them from --pretrained.
PRE_MODEL = ["model.denoiser.depth=1", "model.vision.depth=1", "model.denoiser.num_heads=1"]


def test_pretrain_then_finetune_from_the_cli(data_dir, tmp_path, capsys):
  pre, fine, cache = tmp_path / "pre", tmp_path / "fine", tmp_path / "text_cache"
  assert (
    cli.main(
      [
        "pretrain",
        "--config",
        "tiny",
        "--no-progress",
        *_common(pre, data_dir, "pre", cache),
        *PRE_MODEL,
      ]
    )
    == 0
  )
  assert "step 4/4  loss" in capsys.readouterr().out  # --no-progress prints the loss lines
  # A model override that changes the pre-trained tensors is refused by its key, before any work.
  assert (
    cli.main(
      [
        "finetune",
        "--config",
        "tiny_finetune",
        "--pretrained",
        str(pre),
        *_common(fine, data_dir, "few", cache),
        "model.denoiser.depth=2",
      ]
    )
    == 2
  )
  assert "model.denoiser.depth is 1 there, 2 here" in capsys.readouterr().err
  assert not fine.exists()
  assert (
    cli.main(
      [
        "finetune",
        "--config",
        "tiny_finetune",
        "--pretrained",
        str(pre),
        "--no-progress",
        *_common(fine, data_dir, "few", cache),
      ]
    )
    == 0
  )

  for run in (pre, fine):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4] and all(np.isfinite(r["loss"]) for r in rows)
    assert (run / "loss.png").exists() and (run / "norm_stats.json").exists()
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
  # Fine-tuning reused the pre-training's statistics.
  assert (pre / "norm_stats.json").read_text() == (fine / "norm_stats.json").read_text()

  _, pre_model, _, _ = checkpoints.load_policy(pre)
  cfg, fine_model, _, step = checkpoints.load_policy(fine)
  assert step == 4 and cfg.object_branch
  assert (cfg.denoiser.depth, cfg.vision.depth, cfg.denoiser.num_heads) == (1, 1, 1)
  pre_params = dict(nnx.to_flat_state(nnx.state(pre_model)))
  fine_params = dict(nnx.to_flat_state(nnx.state(fine_model)))
  # branch mode: everything the pre-trained policy has is carried over unchanged.
  assert set(pre_params) < set(fine_params)
  for path, value in pre_params.items():
    assert np.asarray(value[...]).tobytes() == np.asarray(fine_params[path][...]).tobytes(), path
  assert any(
    "value_z" in path_str(p) and np.abs(np.asarray(v[...])).max() > 0
    for p, v in fine_params.items()
  )
