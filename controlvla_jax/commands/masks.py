"""`controlvla masks`: add object masks to a dataset, writing a new DROID-schema dataset.

  controlvla masks --data-dir D --dataset NAME --objects "green toy,blue bowl" --out NAME_masks
      [--provider grounded_sam2] --detector DIR --segmenter DIR   # local Grounding DINO, SAM2
  controlvla masks --data-dir D --dataset NAME --out NAME_masks --provider files --masks-dir M

Masks are made from `--image-key` (default wrist_image_left) and aligned with it. Episodes are
staged in D/NAME_masks.masks/ as they are done, with a digest of their frames and mask files, so
an interrupted run resumes where it stopped and `--overwrite` makes again exactly the episodes
whose sources changed; the end prints the episodes with empty or lost masks (all of it is in
report.json there). The new dataset records the object names, the provider and each episode's
digest in masks.json, and `controlvla finetune` refuses `object_names` that are not those names
in that order. Simulation data needs neither: `controlvla collect` renders ground-truth masks.
"""

from __future__ import annotations

import argparse
import pathlib

from controlvla_jax.errors import UserError
from controlvla_jax.objects import tracker

EPILOG = """\
--provider files reads one file or PNG folder per episode (episode i = the dataset's i-th
episode of its split, counted from the split's start: --split train[10:20] reads episodes 10-19),
under --masks-dir M:
  M/objects.json             optional {"names": ["cube", "bowl"]}: the channels, in order
  M/episode_000000.npz       uint8 [T, N, H, W] under the key "masks" (non-zero = object)
  M/episode_000001.npy       the same array as .npy
  M/episode_000002/*.png     one label image per step (sorted by name): pixel value k > 0 is
                             object k - 1, 0 the background (palette or grayscale PNGs)
Masks at another size than the frames are resized to them (nearest neighbour). Without
objects.json, name the channels with --objects."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--data-dir", required=True, help="TFDS data_dir holding the dataset")
  parser.add_argument("--dataset", required=True, help="dataset name (or name:version)")
  parser.add_argument("--out", required=True, help="name of the new dataset")
  parser.add_argument("--out-data-dir", help="where to write it (default: --data-dir)")
  parser.add_argument(
    "--split", default="train", help="the input's episodes, a TFDS slice allowed: train[:10]"
  )
  parser.add_argument("--objects", help="comma-separated object names, one per mask channel")
  parser.add_argument("--image-key", default="wrist_image_left", help="camera to segment")
  parser.add_argument(
    "--provider",
    choices=["grounded_sam2", "files"],
    default="grounded_sam2",
    help="GroundingDINO + SAM2 (default), or masks given as files",
  )
  tracker.add_model_arguments(parser, "grounded_sam2: ")  # --detector, --segmenter, --box-threshold
  parser.add_argument("--device", help="grounded_sam2: torch device (default: cuda if available)")
  parser.add_argument("--masks-dir", help="files: one mask file or PNG folder per episode")
  parser.add_argument(
    "--overwrite",
    action="store_true",
    help="replace an existing --out dataset, making again every episode whose frames or mask "
    "files changed (and all of them after a change of options)",
  )
  parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _provider(args: argparse.Namespace, names: list[str] | None):
  """-> (episode index -> MaskProvider, the prompt, the channel names, a description,
  episode index -> the files its masks come from, or None)."""
  if args.provider == "grounded_sam2":
    if not (args.detector and args.segmenter and names):
      raise UserError("--provider grounded_sam2 needs --objects, --detector DIR, --segmenter DIR")
    from controlvla_jax.objects import grounded_sam2

    provider = grounded_sam2.GroundedSam2Provider.from_dirs(
      args.detector, args.segmenter, box_threshold=args.box_threshold, device=args.device
    )
    options = f"grounded_sam2 {args.detector} {args.segmenter} box_threshold={args.box_threshold}"
    return (lambda i: provider), names, names, options, None
  if not args.masks_dir:
    raise UserError("--provider files needs --masks-dir")
  from controlvla_jax.objects import files

  stored = files.object_names(args.masks_dir)
  if stored is None and names is None:
    raise UserError(f"name the objects with --objects: {args.masks_dir} has no objects.json")
  prompt = names if stored is not None else None  # without objects.json: channels as stored
  names = names or stored
  channels = files.load_episode(args.masks_dir, 0).shape[1] if stored is None else len(stored)
  if stored is None and channels != len(names):
    raise UserError(
      f"--objects names {len(names)} objects; the masks in {args.masks_dir} have "
      f"{channels} channels"
    )
  return (
    (lambda i: files.FileMaskProvider(args.masks_dir, i)),
    prompt,
    names,
    f"files {args.masks_dir}",
    lambda i: files.episode_sources(args.masks_dir, i),
  )


def check_mask_files(masks_dir: str, indices: list[int]) -> None:
  """Every episode has a mask file or PNG folder: all the missing ones in one message."""
  from controlvla_jax.objects import files

  missing = files.missing_episodes(masks_dir, indices)
  if missing:
    shown = ", ".join(f"episode_{i:06d}" for i in missing[:20])
    more = f" and {len(missing) - 20} more" if len(missing) > 20 else ""
    raise UserError(
      f"--masks-dir {masks_dir} has no masks for {len(missing)} of {len(indices)} episodes: "
      f"{shown}{more}",
      "each needs episode_<i>.npz, .npy or a folder of PNGs episode_<i>/ (controlvla masks "
      "--help); --split picks fewer episodes",
    )


def _note(obj: dict) -> str:
  """ "'cup' first seen at step 3, lost at step 9, 12 empty steps" (one object of the report)."""
  if obj["first_seen"] is None:
    return f"{obj['name']!r} never found"
  parts = [f"first seen at step {obj['first_seen']}"] if obj["first_seen"] else []
  parts += [f"lost at step {obj['lost_at']}"] if obj["lost_at"] is not None else []
  return f"{obj['name']!r} " + ", ".join(parts + [f"{obj['empty_steps']} empty steps"])


def run(args: argparse.Namespace) -> int:
  from controlvla_jax.training import preflight

  preflight.dataset_dir(args.dataset, args.data_dir)  # before any model or TensorFlow loads
  if args.masks_dir and not pathlib.Path(args.masks_dir).is_dir():
    raise UserError(f"--masks-dir {args.masks_dir} does not exist")
  from controlvla_jax.commands import output
  from controlvla_jax.objects import extract

  output.load_tensorflow(getattr(args, "verbose", False))
  names = [s.strip() for s in args.objects.split(",")] if args.objects else None
  if args.provider == "files" and args.masks_dir:
    from controlvla_jax.data import rlds

    check_mask_files(
      args.masks_dir,
      extract.split_indices(rlds.open_builder(args.dataset, args.data_dir), args.split),
    )
  make_provider, prompt, names, source, source_files = _provider(args, names)
  report = extract.extract_masks(
    args.data_dir,
    args.dataset,
    args.out,
    names,
    make_provider,
    prompt=prompt,
    image_key=args.image_key,
    out_data_dir=args.out_data_dir,
    source=source,
    source_files=source_files,
    split=args.split,
    overwrite=args.overwrite,
    progress=not args.quiet,
  )
  eps = report["episodes"]
  problems = 0
  for ep in eps:
    notes = [_note(o) for o in ep["objects"] if o["empty_steps"]]
    if notes:
      problems += 1
      print(f"episode {ep['episode']} ({ep['steps']} steps): " + "; ".join(notes))
  changed = sum(e["changed"] for e in eps)
  again = f", {changed} made again (their frames or mask files changed)" if changed else ""
  print(
    f"wrote {report['out']}: {len(eps)} episodes ({sum(e['reused'] for e in eps)} from "
    f"staged masks{again}), {problems} with empty or lost masks; objects "
    f"{report['objects']} (masks.json); report in "
    f"{extract.stage_dir(args.out_data_dir or args.data_dir, args.out) / 'report.json'}"
  )
  return 0
