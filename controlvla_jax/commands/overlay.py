"""`controlvla overlay --data-dir D --dataset NAME --episode 0 --out overlay.png`: masks, by eye.

Reads one episode of a dataset in DROID's schema with `observation/object_masks` and saves a grid
of frames with their masks drawn in distinct colours (object names in the legend), optionally a
GIF/MP4 of the whole episode. Object names and the image the masks align with come from the
collection manifest (`D/NAME.collection.json`) when there is one.
"""

from __future__ import annotations

import argparse
import json
import pathlib


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--data-dir", required=True, help="TFDS data_dir holding the dataset")
  parser.add_argument("--dataset", required=True, help="dataset name (or name:version)")
  parser.add_argument("--episode", type=int, default=0, help="episode index in the train split")
  parser.add_argument("--out", required=True, help="image file for the grid (png)")
  parser.add_argument(
    "--image-key",
    help="observation camera the masks align with (default: the manifest's, else wrist_image_left)",
  )
  parser.add_argument("--names", help="comma-separated object names for the legend")
  parser.add_argument("--frames", type=int, default=8, help="frames in the grid")
  parser.add_argument("--scale", type=int, default=4, help="integer upscaling of each frame")
  parser.add_argument("--video", help="also write every frame's overlay here (.gif or .mp4)")


def read_episode(data_dir: str, dataset: str, index: int, image_key: str) -> dict:
  """frames uint8 [T, H, W, 3], masks uint8 [T, N, H, W], instruction, file_path of one episode."""
  from controlvla_jax.data import rlds

  tf = rlds.import_tf()
  import numpy as np

  builder = rlds.open_builder(dataset, data_dir)
  total = builder.info.splits["train"].num_examples
  if not 0 <= index < total:
    raise ValueError(f"episode {index} out of range: the dataset has {total}")
  episode = next(iter(builder.as_dataset(split=f"train[{index}:{index + 1}]")))
  steps = list(episode["steps"].as_numpy_iterator())
  if "object_masks" not in steps[0]["observation"]:
    raise ValueError(f"dataset {dataset!r} has no observation/object_masks")
  return {
    "frames": np.stack([s["observation"][image_key] for s in steps]),
    "masks": np.stack([s["observation"]["object_masks"] for s in steps]),
    "instruction": steps[0]["language_instruction"].decode(),
    "file_path": tf.get_static_value(episode["episode_metadata"]["file_path"]).decode(),
  }


def _manifest(data_dir: str, dataset: str) -> dict:
  path = pathlib.Path(data_dir) / f"{dataset.partition(':')[0]}.collection.json"
  return json.loads(path.read_text()) if path.exists() else {}


def run(args: argparse.Namespace) -> int:
  from controlvla_jax.objects import overlay

  manifest = _manifest(args.data_dir, args.dataset)
  aligned = manifest.get("mask_image_key")
  image_key = args.image_key or aligned or "wrist_image_left"
  if aligned and image_key != aligned:
    raise SystemExit(
      f"the masks of {args.dataset!r} were rendered for {aligned!r}, not {image_key!r}"
    )
  ep = read_episode(args.data_dir, args.dataset, args.episode, image_key)
  n = ep["masks"].shape[1]
  if args.names:
    names = [s.strip() for s in args.names.split(",")]
  elif manifest:
    task = manifest["episodes"][args.episode]["task"]
    names = manifest["tasks"][task]["objects"]
  else:
    names = []
  # Channels past a task's own objects pad a multi-task dataset to its N and are always empty.
  filler = "(padding)" if manifest and not args.names else "object {}"
  names = (list(names) + [filler.format(i) for i in range(len(names), n)])[:n]
  title = f'{ep["file_path"]}: "{ep["instruction"]}" ({image_key})'
  steps = overlay.grid(
    ep["frames"], ep["masks"], names, args.out, count=args.frames, scale=args.scale, title=title
  )
  print(
    f"wrote {args.out}: steps {[int(t) for t in steps]} of {len(ep['frames'])}; objects {names}"
  )
  if args.video:
    overlay.save_video(ep["frames"], ep["masks"], args.video, scale=args.scale)
    print(f"wrote {args.video}")
  return 0
