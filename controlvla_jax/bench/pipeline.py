"""Input-pipeline throughput: `make_dataset` over a DROID-schema dataset written here.

The dataset has DROID's camera size (180 x 320 JPEG frames), so decoding, resizing and the
training augmentation do the work they do on DROID; only the model's image size changes between
the tiny and the paper figures.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from controlvla_jax import config as config_lib
from controlvla_jax.models.config import PolicyConfig

CAMERA = (180, 320, 3)


def episode(r: np.random.Generator, steps: int, index: int) -> dict:
  """A smooth random scene drifting across the frame (JPEG sizes like a real camera's)."""
  y, x = np.mgrid[0 : CAMERA[0], 0 : CAMERA[1]].astype(np.float32)
  base = np.stack([x / 2, y, 128 + 0 * x], -1)
  frames = []
  for t in range(steps):
    shift = 40 * np.sin(0.1 * t + index)
    img = base + shift + r.normal(0, 6, CAMERA)
    frames.append(np.clip(img, 0, 255).astype(np.uint8))
  pose = np.cumsum(r.normal(0, 0.01, (steps, 6)), 0)
  target = np.concatenate([pose[1:], pose[-1:]])  # the pose commanded at each step
  steps_d = {
    "observation": {
      "wrist_image_left": np.stack(frames),
      "cartesian_position": pose,
      "gripper_position": r.uniform(0, 1, (steps, 1)),
    },
    "action": np.concatenate([target, r.uniform(0, 1, (steps, 1))], 1),
    "action_dict": {"cartesian_position": target},
    "language_instruction": "put the marker in the cup",
  }
  return {
    "steps": steps_d,
    "episode_metadata": {"file_path": f"bench/success/{index}/trajectory.h5"},
  }


def write(data_dir: str, episodes: int = 12, steps: int = 60) -> None:
  from controlvla_jax.data import writer

  r = np.random.default_rng(0)
  writer.write_dataset(
    (episode(r, steps, i) for i in range(episodes)), data_dir, "bench", image_shape=CAMERA
  )


def experiment(model: PolicyConfig, data_dir: str, batch: int) -> config_lib.ExperimentConfig:
  data = config_lib.DataConfig(
    datasets=(config_lib.DatasetSpec("bench", data_dir),), batch_size=batch, shuffle_buffer=1000
  )
  return config_lib.ExperimentConfig(model=model.replace(object_branch=False), data=data)


def samples_per_s(model: PolicyConfig, data_dir: str, batch: int, batches: int) -> dict:
  """Training-mode batches (shuffle, augment) after two warm-up batches."""
  from controlvla_jax.data import pipeline
  from controlvla_jax.serving.policy import hash_embedder, identity_norm_stats

  cfg = experiment(model, data_dir, batch)
  with pipeline.make_dataset(
    cfg,
    identity_norm_stats(cfg.model),
    hash_embedder(model.text_dim),
    train=True,
    process_index=0,
    process_count=1,
  ) as ds:
    for _ in range(2):
      next(ds)
    start = time.perf_counter()
    for _ in range(batches):
      b = next(ds)
    wall = time.perf_counter() - start
  assert b.observation.image.shape[0] == batch
  return {
    "samples_per_s": batches * batch / wall,
    "batch": batch,
    "batches": batches,
    "image_size": model.vision.image_size,
    "camera": "x".join(map(str, CAMERA[:2])),
  }


def run(models: dict[str, PolicyConfig], batch: int, batches: int) -> dict:
  """{name: throughput} for each model's image size, on one temporary dataset."""
  with tempfile.TemporaryDirectory() as tmp:
    start = time.perf_counter()
    write(tmp)
    written = time.perf_counter() - start
    out = {name: samples_per_s(m, tmp, batch, batches) for name, m in models.items()}
  for v in out.values():
    v["dataset_write_s"] = written
  return out
