"""Input-pipeline throughput (samples/s per host) at the tiny (64) and the paper (224) image size.

  .venv/bin/python benchmarks/pipeline.py --out benchmarks/pipeline.json
  .venv/bin/python benchmarks/pipeline.py --sizes 224 --batches 10   # a quick look

Writes a DROID-shaped dataset into a temporary directory (three 180x320 cameras per step, JPEG
sizes like a real scene's, the writer's full schema), then times `pipeline.make_dataset` after a
warm-up: training mode (shuffle, crop/rotation/colour jitter) and eval mode (centre crop only),
with and without object masks; training with data.deterministic on (the default) and off, to
price determinism. Prints a table and writes the numbers as JSON, with the CPU model (lscpu), the
cores this process may use and the load average before each run (the machine may be shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import pathlib
import subprocess
import tempfile
import time

import numpy as np

CAMERA = (180, 320, 3)


def scene(r: np.random.Generator, steps: int, index: int, num_objects: int) -> dict:
  """A textured scene panning across the frame, an arm pose drifting, masks of two boxes."""
  y, x = np.mgrid[0 : CAMERA[0], 0 : CAMERA[1]].astype(np.float32)
  texture = 60 * np.sin(x / 9 + index) * np.cos(y / 13) + r.normal(0, 8, CAMERA[:2])
  frames, masks = [], np.zeros((steps, num_objects, *CAMERA[:2]), np.uint8)
  for t in range(steps):
    shift = np.roll(texture, 3 * t, axis=1)
    frames.append(
      np.clip(np.stack([128 + shift, 100 + 0.5 * shift, 90 - shift], -1), 0, 255).astype(np.uint8)
    )
    for k in range(num_objects):
      masks[
        t, k, 40 + 30 * k : 80 + 30 * k, (5 * t + 60 * k) % 250 : (5 * t + 60 * k) % 250 + 50
      ] = 1
  cams = np.stack(frames)
  pose = np.cumsum(r.normal(0, 0.01, (steps, 6)), 0)
  grip = r.uniform(0, 1, (steps, 1))
  obs = {
    "wrist_image_left": cams,
    "exterior_image_1_left": cams[:, ::-1],
    "exterior_image_2_left": cams[:, :, ::-1],
    "cartesian_position": pose,
    "gripper_position": grip,
  }
  if num_objects:
    obs["object_masks"] = masks
  target = np.concatenate([pose[1:], pose[-1:]])  # the pose commanded at each step
  return {
    "steps": {
      "observation": obs,
      "action": np.concatenate([target, grip], 1),
      "action_dict": {"cartesian_position": target, "gripper_position": grip},
      "language_instruction": f"put object {index % 4} in the bin",
    },
    "episode_metadata": {"file_path": f"bench/success/{index}/trajectory.h5"},
  }


def experiment(data_dir: str, size: int, batch: int, objects: bool, deterministic: bool | None):
  from controlvla_jax import config
  from controlvla_jax.models import config as mc

  model = mc.tiny(
    object_branch=objects, text_dim=8, vision=dataclasses.replace(mc.TINY_VISION, image_size=size)
  )
  switch = {} if deterministic is None else {"deterministic": deterministic}
  data = config.DataConfig(
    datasets=(config.DatasetSpec("bench", data_dir),),
    batch_size=batch,
    shuffle_buffer=2000,
    **switch,
  )
  return config.ExperimentConfig(model=model, data=data)


def has_switch() -> bool:
  """Whether this version of the pipeline has data.deterministic."""
  import dataclasses as dc

  from controlvla_jax import config

  return "deterministic" in {f.name for f in dc.fields(config.DataConfig)}


def machine() -> dict:
  try:
    out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    model = next(x.split(":", 1)[1].strip() for x in out.splitlines() if x.startswith("Model name"))
  except (OSError, subprocess.CalledProcessError, StopIteration):
    model = "unknown"
  return {"cpu": model, "cores": len(os.sched_getaffinity(0)), "cpus": os.cpu_count()}


def measure(cfg, train: bool, batches: int) -> tuple[float, float]:
  """(samples/s, CPU ms per sample over all threads) over up to `batches` batches after 3
  warm-up batches (eval stops at its pass's end)."""
  from controlvla_jax.data import normalize, pipeline

  d = cfg.model.action_dim
  unit = normalize.Stats(
    np.zeros(d), np.ones(d), -np.ones(d), np.ones(d), 1, -np.ones(d), np.ones(d)
  )
  embed = lambda texts: np.stack([np.full(8, len(t), np.float32) for t in texts])
  with pipeline.make_dataset(
    cfg, normalize.NormStats(unit, unit), embed, train=train, process_index=0, process_count=1
  ) as it:
    for _ in range(3):
      next(it)
    start, cpu, n = time.perf_counter(), time.process_time(), 0
    for b in itertools.islice(it, batches):
      n += b.actions.shape[0]
    return n / (time.perf_counter() - start), 1e3 * (time.process_time() - cpu) / n


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default="benchmarks/pipeline.json")
  parser.add_argument("--sizes", type=int, nargs="+", default=[64, 224])
  parser.add_argument("--batch", type=int, default=32)
  parser.add_argument("--batches", type=int, default=30)
  parser.add_argument("--episodes", type=int, default=16)
  parser.add_argument("--steps", type=int, default=80)
  args = parser.parse_args()
  os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
  from controlvla_jax.data import writer

  rows = []
  with tempfile.TemporaryDirectory() as tmp:
    r = np.random.default_rng(0)
    start = time.perf_counter()
    writer.write_dataset(
      (scene(r, args.steps, i, 2) for i in range(args.episodes)),
      tmp,
      "bench",
      image_shape=CAMERA,
      num_objects=2,
    )
    write_s = time.perf_counter() - start
    switches = (True, False) if has_switch() else (None,)
    modes = [
      (f"train{'' if d is None else ' det' if d else ' fast'}", True, False, d) for d in switches
    ]
    modes += [("train+masks", True, True, switches[0]), ("eval", False, False, switches[0])]
    for size in args.sizes:
      for mode, train, objects, det in modes:
        load = os.getloadavg()[0]
        rate, cpu_ms = measure(experiment(tmp, size, args.batch, objects, det), train, args.batches)
        rows.append(
          {
            "image_size": size,
            "mode": mode,
            "samples_per_s": round(rate, 1),
            "cpu_ms_per_sample": round(cpu_ms, 2),
            "batch": args.batch,
            "load_avg_1min_before": round(load, 2),
          }
        )
        print(
          f"{size:>5}  {mode:<12} {rate:8.1f} samples/s  {cpu_ms:5.2f} CPU ms/sample  "
          f"(load {load:.2f})",
          flush=True,
        )
  result = {
    **machine(),
    "camera": "x".join(map(str, CAMERA[:2])),
    "dataset": {"episodes": args.episodes, "steps": args.steps, "write_s": round(write_s, 1)},
    "rows": rows,
  }
  print("\n| image size | mode | samples/s | CPU ms/sample |\n| --- | --- | --- | --- |")
  for row in rows:
    print(
      f"| {row['image_size']} | {row['mode']} | {row['samples_per_s']} | "
      f"{row['cpu_ms_per_sample']} |"
    )
  pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
  pathlib.Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
