"""A tiny few-shot fine-tune from memory vs through the input pipeline, against the step's own rate.

  .venv/bin/python benchmarks/in_memory.py --json benchmarks/in_memory.json

Writes a few-shot set in DROID's schema (12 demos x 60 steps, 180x320 JPEG wrist frames, two
object masks per frame, commanded poses), then runs the trainer itself (`trainer.train`, full
fine-tuning of the tiny policy with its object branch, batch 64, training augmentation on,
repeat-frame 0.5) twice: with data.in_memory (data/memory.py: decoded once, gathered and
augmented in JAX) and through the pipeline (pipeline.make_dataset: JPEG decode and OpenCV
augmentation per window on the host). The rate of each is the trainer's own steps_per_s over
the logged intervals after the first (which holds the compilation). Beside them, the step's own
rate: the same jitted train step on one batch already on the device. All in one process, on the
same cores, with the load recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np

CAMERA = (180, 320, 3)


def demo(r: np.random.Generator, steps: int, index: int) -> dict:
  """A textured scene panning by, an arm drifting, two boxes' masks, the commanded poses."""
  y, x = np.mgrid[0 : CAMERA[0], 0 : CAMERA[1]].astype(np.float32)
  texture = 60 * np.sin(x / 9 + index) * np.cos(y / 13) + r.normal(0, 8, CAMERA[:2])
  frames, masks = [], np.zeros((steps, 2, *CAMERA[:2]), np.uint8)
  for t in range(steps):
    shift = np.roll(texture, 3 * t, axis=1)
    frames.append(
      np.clip(np.stack([128 + shift, 100 + 0.5 * shift, 90 - shift], -1), 0, 255).astype(np.uint8)
    )
    for k in range(2):
      masks[
        t, k, 40 + 30 * k : 80 + 30 * k, (5 * t + 60 * k) % 250 : (5 * t + 60 * k) % 250 + 50
      ] = 1
  pose = np.cumsum(r.normal(0, 0.01, (steps, 6)), 0)
  grip = np.clip(np.linspace(-0.5, 1.5, steps), 0, 1)[:, None]
  target = pose + 0.005
  cams = np.stack(frames)
  obs = {
    "wrist_image_left": cams,
    "exterior_image_1_left": cams[:, ::-1],
    "exterior_image_2_left": cams[:, :, ::-1],
    "cartesian_position": pose,
    "gripper_position": grip,
    "object_masks": masks,
  }
  return {
    "steps": {
      "observation": obs,
      "action": np.concatenate([target, grip], 1),
      "action_dict": {"cartesian_position": target},
      "language_instruction": "put the toy in the bowl",
    },
    "episode_metadata": {"file_path": f"bench/success/{index}/trajectory.h5"},
  }


def experiment(data_dir: str, workdir: str, in_memory: bool, steps: int, batch: int):
  from controlvla_jax import config
  from controlvla_jax.models import config as mc

  model = mc.tiny(text_dim=8, proprio_dim=16, proprio_keys=(3, 6, 6, 1)).with_object_branch()
  data = config.DataConfig(
    datasets=(config.DatasetSpec("fewshot", data_dir),),
    batch_size=batch,
    shuffle_buffer=4000,
    proprio="relative",
    frame_stride=2,
    repeat_frame_prob=0.5,
    in_memory=in_memory,
  )
  return config.ExperimentConfig(
    model=model,
    data=data,
    optim=config.OptimizerConfig(warmup_steps=10),
    finetune=config.FinetuneConfig(mode="full", use_pretrained=False),
    train=config.TrainConfig(
      steps=steps + 10, log_every=10, checkpoint_every=10**6, workdir=workdir
    ),
  )


def stats_for(cfg):
  from controlvla_jax.serving.policy import identity_norm_stats

  return identity_norm_stats(cfg.model)


def loop_rate(cfg, steps: int) -> dict:
  """The trainer's loop (its data-source function, global_batch, the jitted step) timed over
  `steps` steps after 3 warm-up steps: wall and CPU seconds of this process (the pipeline's
  worker threads included, so CPU time is all the work each step costs)."""
  import jax

  from controlvla_jax.data.sharding import global_batch
  from controlvla_jax.serving.policy import hash_embedder
  from controlvla_jax.training import sharding, state as state_lib, step as step_lib, trainer

  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = state_lib.init_state(setup, state_lib.init_params(cfg, setup))
  it = trainer.pipeline_batches(cfg, stats_for(cfg), hash_embedder(cfg.model.text_dim))(0)
  fn = step_lib.jit_train_step(cfg, setup)
  for _ in range(3):
    state, m = fn(state, global_batch(next(it), setup.mesh))
    jax.block_until_ready(m)
  wall, cpu = time.perf_counter(), time.process_time()
  for _ in range(steps):
    state, m = fn(state, global_batch(next(it), setup.mesh))
    jax.block_until_ready(m)
  wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
  getattr(it, "close", lambda: None)()
  return {
    "steps_per_s": steps / wall,
    "samples_per_s": steps * cfg.data.batch_size / wall,
    "step_ms": wall / steps * 1e3,
    "cpu_ms_per_step": cpu / steps * 1e3,
  }


def trainer_run(cfg) -> dict:
  """trainer.train itself, for the record: its logged steps_per_s after the first interval."""
  from controlvla_jax.serving.policy import hash_embedder
  from controlvla_jax.training import trainer

  stats = stats_for(cfg)
  batches = trainer.pipeline_batches(cfg, stats, hash_embedder(cfg.model.text_dim))
  trainer.train(cfg, "finetune", batches=batches, stats=stats, progress=False)
  lines = [
    json.loads(ln)
    for ln in (pathlib.Path(cfg.train.workdir) / "metrics.jsonl").read_text().splitlines()
    if ln.strip()
  ]
  rates = [ln["steps_per_s"] for ln in lines[1:]]
  return {
    "steps_per_s": statistics.median(rates),
    "all": rates,
    "samples_per_s": statistics.median(rates) * cfg.data.batch_size,
  }


def step_rate(cfg, steps: int) -> dict:
  """The jitted train step alone, on one in-memory batch already on the device."""
  import jax

  from controlvla_jax.bench import timing
  from controlvla_jax.data import memory
  from controlvla_jax.serving.policy import hash_embedder
  from controlvla_jax.training import sharding, state as state_lib, step as step_lib

  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = state_lib.init_state(setup, state_lib.init_params(cfg, setup))
  store = memory.load(cfg, stats_for(cfg), hash_embedder(cfg.model.text_dim))
  feeder = memory.Feeder(cfg, store, setup.mesh)
  batch = jax.block_until_ready(feeder(0))
  fn = step_lib.jit_train_step(cfg, setup)
  t, _ = timing.time_train_steps(fn, state, batch, steps, warmup=2)
  aug = timing.median_ms(lambda: timing.block(feeder(1)), 10, warmup=2)
  return {
    "steps_per_s": 1e3 / t["ms"],
    "step_ms": t["ms"],
    "cpu_ms_per_step": t["cpu_ms"],
    "batch_ms": aug["ms"],
    "batch_cpu_ms": aug["cpu_ms"],
    "samples_per_s": cfg.data.batch_size * 1e3 / t["ms"],
    "frames_mb": store.frame_bytes / 2**20,
    "windows": store.num_windows,
  }


def source_rate(cfg, batches: int) -> dict:
  """Batches of the data source alone, no model step: what it can feed a fast accelerator."""
  import jax

  from controlvla_jax.serving.policy import hash_embedder
  from controlvla_jax.training import trainer

  make = trainer.pipeline_batches(cfg, stats_for(cfg), hash_embedder(cfg.model.text_dim))
  it = make(0)
  for _ in range(3):  # warm-up: loading, compilation, worker start
    jax.block_until_ready(next(it))
  start = time.perf_counter()
  for _ in range(batches):
    jax.block_until_ready(next(it))
  wall = time.perf_counter() - start
  getattr(it, "close", lambda: None)()
  return {
    "samples_per_s": batches * cfg.data.batch_size / wall,
    "steps_per_s": batches / wall,
    "batches": batches,
  }


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--json", default="benchmarks/in_memory.json")
  parser.add_argument("--steps", type=int, default=60)
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--demos", type=int, default=12)
  args = parser.parse_args()
  os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
  from controlvla_jax import provenance
  from controlvla_jax.bench import timing
  from controlvla_jax.data import writer

  out = {
    "machine": {**provenance.machine(), "load_start": timing.load_average()},
    "demos": args.demos,
    "batch": args.batch,
    "steps": args.steps,
  }
  with tempfile.TemporaryDirectory() as tmp:
    r = np.random.default_rng(0)
    writer.write_dataset(
      (demo(r, 60, i) for i in range(args.demos)), tmp, "fewshot", image_shape=CAMERA, num_objects=2
    )
    cfg = lambda name, mem: experiment(tmp, f"{tmp}/{name}", mem, args.steps, args.batch)
    for name, fn in (
      ("step alone", lambda: step_rate(cfg("step", True), args.steps)),
      ("in memory", lambda: loop_rate(cfg("memory", True), args.steps)),
      ("pipeline", lambda: loop_rate(cfg("pipeline", False), args.steps)),
      ("trainer, in memory", lambda: trainer_run(cfg("trainer", True))),
      ("in memory, source alone", lambda: source_rate(cfg("m2", True), 20)),
      ("pipeline, source alone", lambda: source_rate(cfg("p2", False), 20)),
    ):
      load = timing.load_average()
      out[name] = {**fn(), "load_before": load}
      print(
        f"{name}: {out[name]['samples_per_s']:.0f} samples/s "
        f"({out[name]['steps_per_s']:.2f} steps/s, load {load:.1f})",
        file=sys.stderr,
        flush=True,
      )
  out["machine"]["load_end"] = timing.load_average()
  alone = out["step alone"]["samples_per_s"]
  rows = [
    ("the train step alone (one batch on the device)", out["step alone"]),
    ("training loop, data.in_memory", out["in memory"]),
    ("training loop, input pipeline", out["pipeline"]),
    ("trainer.train, data.in_memory (its logged rate)", out["trainer, in memory"]),
    ("data.in_memory batches alone (no step)", out["in memory, source alone"]),
    ("input pipeline batches alone (no step)", out["pipeline, source alone"]),
  ]
  text = ["| source | samples/s | vs the step alone | CPU ms per step |", "|---|---|---|---|"]
  text += [
    f"| {n} | {x['samples_per_s']:.0f} | {x['samples_per_s'] / alone:.2f}x | "
    f"{x.get('cpu_ms_per_step', float('nan')):.0f} |"
    for n, x in rows
  ]
  ratio = lambda a, b: out[a]["samples_per_s"] / out[b]["samples_per_s"]
  text.append(
    f"\nin memory vs pipeline: {ratio('in memory', 'pipeline'):.2f}x in the trainer, "
    f"{ratio('in memory, source alone', 'pipeline, source alone'):.1f}x as sources alone; "
    f"one in-memory batch (gather + augment): {out['step alone']['batch_ms']:.1f} ms wall, "
    f"{out['step alone']['batch_cpu_ms']:.1f} ms CPU"
  )
  out["table"] = "\n".join(text)
  pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
  print(out["table"])
  return 0


if __name__ == "__main__":
  sys.exit(main())
