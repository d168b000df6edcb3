"""`controlvla collect --tasks pick-place-v3 --episodes 20 --out-dir D --name NAME`: expert demos.

Writes the DROID-schema dataset `D/NAME/1.0.1/`, its manifest `D/NAME.collection.json` (layout
seed and success of every episode) and the resumable staging folder `D/NAME.staging/` (see
`sim/collect.py`). Running the same command again finishes an interrupted collection.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument(
    "--tasks",
    required=True,
    help="comma-separated Meta-World tasks, or ml45-train / ml45-test / all",
  )
  parser.add_argument("--episodes", type=int, default=20, help="demos per task")
  parser.add_argument(
    "--seed", type=int, default=0, help="episode k of a task is laid out by seed + k"
  )
  parser.add_argument("--out-dir", required=True, help="TFDS data_dir to write into")
  parser.add_argument("--name", required=True, help="dataset name, e.g. sim_pick_place")
  parser.add_argument(
    "--camera", default="gripperPOV", help="policy camera, the one masks are rendered from"
  )
  parser.add_argument(
    "--exterior-camera",
    default="corner3",
    help="third-person camera (exterior_image_1_left) if --camera is gripperPOV",
  )
  parser.add_argument("--image-size", type=int, default=64, help="side of images and masks")
  parser.add_argument("--max-steps", type=int, default=500, help="episode length limit")
  parser.add_argument("--workers", type=int, default=2, help="parallel processes (1: in-process)")
  parser.add_argument(
    "--appearance",
    choices=["canonical", "random"],
    default="canonical",
    help="random: each episode's own object hues, table texture and lights (sim/appearance.py), "
    "recorded in the manifest; never a graded test condition",
  )


def run(args: argparse.Namespace) -> int:
  import time

  from controlvla_jax.sim import collect, tasks

  names = tasks.parse(args.tasks)
  settings = collect.Settings(
    camera=args.camera,
    image_size=args.image_size,
    exterior_camera=args.exterior_camera,
    max_steps=args.max_steps,
    appearance=args.appearance,
  )
  start = time.time()
  manifest = collect.collect(
    names, args.episodes, args.seed, args.out_dir, args.name, settings, workers=args.workers
  )
  print(
    f"\n{len(manifest['episodes'])} episodes in {time.time() - start:.0f} s -> "
    f"{args.out_dir}/{args.name}/{manifest['version']} (masks on {manifest['mask_image_key']})"
  )
  for task, info in manifest["tasks"].items():
    lengths = [e["length"] for e in manifest["episodes"] if e["task"] == task]
    print(
      f"  {task:<28} expert success {info['success_rate']:.0%}  mean length "
      f"{sum(lengths) / len(lengths):.0f}  objects {', '.join(info['objects'])}"
    )
  return 0
