"""Wall time of `controlvla stats` (data.stats.compute_stats) on a DROID-schema dataset.

  .venv/bin/python benchmarks/stats_time.py --data-dir DIR            # writes DIR/bench_stats once
  .venv/bin/python benchmarks/stats_time.py --data-dir DIR --episodes 200 --steps 60 --shards 8
  .venv/bin/python benchmarks/stats_time.py --data-dir DIR2 --steps 300 --camera 45 80

The dataset has DROID's full schema: three 180x320 JPEG cameras per step (textured frames, JPEG
sizes like a real scene's; `--camera H W` makes them smaller, so that DROID-length episodes of
300 steps are quick to write), poses, actions and action_dict, in `--shards` tfrecord files; it
is written once and reused, so runs before and after a change read the same bytes (a different
shape needs another `--data-dir`). Prints one JSON
line: the wall and CPU (all threads) seconds of each repeat in this process (the first one also
starts TensorFlow and may find the files out of the page cache), the CPU model, the core count
and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import time

import numpy as np

CAMERA = (180, 320, 3)
NAME = "bench_stats"


def episode(r: np.random.Generator, steps: int, index: int, camera=CAMERA) -> dict:
  y, x = np.mgrid[0 : camera[0], 0 : camera[1]].astype(np.float32)
  texture = 60 * np.sin(x / 9 + index) * np.cos(y / 13)
  frames = []
  for t in range(steps):
    shift = np.roll(texture, 3 * t, axis=1) + r.normal(0, 8, camera[:2])
    frames.append(np.clip(np.stack([128 + shift, 100 + 0.5 * shift, 90 - shift], -1), 0, 255))
  cams = np.stack(frames).astype(np.uint8)
  pose = np.cumsum(r.normal(0, 0.01, (steps, 6)), 0)
  grip = r.uniform(0, 1, (steps, 1))
  obs = {
    "wrist_image_left": cams,
    "exterior_image_1_left": cams[:, ::-1],
    "exterior_image_2_left": cams[:, :, ::-1],
    "cartesian_position": pose,
    "gripper_position": grip,
    "joint_position": r.normal(size=(steps, 7)),
  }
  target = pose + r.normal(0, 0.002, pose.shape)
  return {
    "steps": {
      "observation": obs,
      "action": np.concatenate([target, grip], 1),
      "action_dict": {"cartesian_position": target, "gripper_position": grip},
      "language_instruction": f"put object {index % 4} in the bin",
    },
    "episode_metadata": {"file_path": f"bench/success/{index}/trajectory.h5"},
  }


def ensure_dataset(data_dir: str, episodes: int, steps: int, shards: int, camera=CAMERA) -> float:
  """Writes the dataset unless it is there; returns the seconds writing took (0 when reused)."""
  if (pathlib.Path(data_dir) / NAME).exists():
    return 0.0
  from controlvla_jax.data import writer

  r = np.random.default_rng(0)
  start = time.perf_counter()
  writer.write_dataset(
    (episode(r, steps, i, camera) for i in range(episodes)),
    data_dir,
    NAME,
    image_shape=camera,
    num_shards=shards,
  )
  return time.perf_counter() - start


def cpu_model() -> str:
  try:
    out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
  except (OSError, subprocess.CalledProcessError):
    return "unknown"
  return next(
    (line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")),
    "unknown",
  )


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--data-dir", required=True)
  parser.add_argument("--episodes", type=int, default=200)
  parser.add_argument("--steps", type=int, default=60)
  parser.add_argument("--shards", type=int, default=8)
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--camera", type=int, nargs=2, default=CAMERA[:2], metavar=("H", "W"))
  args = parser.parse_args()
  os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
  camera = (*args.camera, 3)
  written = ensure_dataset(args.data_dir, args.episodes, args.steps, args.shards, camera)
  from controlvla_jax import config
  from controlvla_jax.data import stats

  cfg = config.ExperimentConfig(
    data=config.DataConfig(
      datasets=(config.DatasetSpec(NAME, args.data_dir),), action_space="relative_10d"
    )
  )
  walls, cpus, loads = [], [], []
  for _ in range(args.repeats):
    loads.append(os.getloadavg()[0])
    start, cpu = time.perf_counter(), time.process_time()
    got = stats.compute_stats(cfg, progress=False)
    walls.append(time.perf_counter() - start)
    cpus.append(time.process_time() - cpu)
  print(
    json.dumps(
      {
        "stats_s": [round(w, 2) for w in walls],
        "cpu_s": [round(c, 2) for c in cpus],
        "episodes": args.episodes,
        "steps": args.steps,
        "shards": args.shards,
        "camera": list(camera[:2]),
        "actions": got.actions.count,
        "write_s": round(written, 1),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "load_avg_1min_before": [round(x, 2) for x in loads],
      }
    )
  )


if __name__ == "__main__":
  main()
