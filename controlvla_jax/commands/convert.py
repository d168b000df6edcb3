"""`controlvla convert FORMAT SRC --data-dir D --name NAME`: your demonstrations as the
DROID-schema dataset every other command reads.

Fields are found by name, the mapping is printed before anything is written, and `--map` changes
any of it (`--dry-run` prints it and stops). The dataset is written to D/NAME/1.0.1/ in episode
order; `controlvla masks`, `stats`, `pretrain` and `finetune` then read it by name.
"""

from __future__ import annotations

import argparse
import pathlib
import time

from controlvla_jax.errors import UserError

FORMATS = ("lerobot", "hdf5", "npz", "example")
EPILOG = """\
formats, with an example each:
  lerobot   a LeRobot v3 dataset folder (meta/info.json, parquet episodes, MP4 videos):
              controlvla convert lerobot ~/lerobot/my_so100_pick --data-dir data --name my_demos \\
                  --map pose=observation.state[0:6] gripper=observation.state[6]
            cameras, pose and gripper are found by feature name (x, y, z, roll, pitch, yaw or
            qx..qw; "gripper"; a camera with "wrist" in its key is the policy's camera)
  hdf5      a robomimic-style HDF5 file (data/demo_N/{actions, obs/...}; robomimic, LIBERO):
              controlvla convert hdf5 lift_ph_image.hdf5 --data-dir data --name lift \\
                  --instruction "lift the cube" [--filter-key train]
            robosuite names by default: obs/robot0_eye_in_hand_image, robot0_eef_pos + _quat,
            robot0_gripper_qpos, actions[-1] as the gripper command
  npz       a folder of one .npz (or .h5) file per episode, arrays named image,
            cartesian_position, gripper_position [, target_pose, gripper_command,
            exterior_image, object_masks, instruction]:
              controlvla convert npz my_episodes --data-dir data --name my_demos
  example   writes six made-up episodes in the npz layout, and their masks in SRC/masks/:
              controlvla convert example my_episodes

fields (--map FIELD=KEY, KEY[i], KEY[i:j] or KEY+KEY):
  image (required), pose (required: xyz + --rotation), gripper (required), exterior_image,
  target_pose (default: the next observed pose), gripper_command (default: gripper),
  object_masks. --range FIELD=OPEN,CLOSED rescales a gripper to DROID's 0 open .. 1 closed."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("format", choices=FORMATS, help="what SRC is (see below)")
  parser.add_argument("src", metavar="SRC", help="the dataset folder or file")
  parser.add_argument("--data-dir", help="TFDS data_dir to write into")
  parser.add_argument("--name", help="the new dataset's name, e.g. my_demos")
  parser.add_argument(
    "--map",
    nargs="+",
    action="extend",
    default=[],
    metavar="FIELD=KEY",
    help="take a field from another key, e.g. pose=observation.state[0:6]",
  )
  parser.add_argument(
    "--rotation",
    choices=["euler_xyz", "quat_xyzw", "quat_wxyz", "axis_angle"],
    help="how pose and target_pose hold their rotation (default: found by name; "
    "euler_xyz for lerobot and npz, quat_xyzw for hdf5)",
  )
  parser.add_argument(
    "--range",
    nargs="+",
    action="extend",
    default=[],
    metavar="FIELD=OPEN,CLOSED",
    help="rescale gripper or gripper_command so OPEN -> 0 and CLOSED -> 1",
  )
  parser.add_argument("--instruction", default="", help="the task in words, where none is stored")
  parser.add_argument(
    "--image-size", metavar="H,W", help="resize every camera's frames (default: as stored)"
  )
  parser.add_argument("--episodes", metavar="I:J", help="only these episodes (a Python slice)")
  parser.add_argument("--filter-key", help="hdf5: only the demos of mask/FILTER (e.g. train)")
  parser.add_argument("--dry-run", action="store_true", help="print the mapping; write nothing")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")


def open_source(args: argparse.Namespace):
  """(reader, default mapping, default rotation, default ranges) of SRC."""
  if args.format == "lerobot":
    from controlvla_jax.data import lerobot

    ds = lerobot.LeRobotV3(args.src)
    mapping, rotation = lerobot.default_mapping(ds)
    return ds, mapping, rotation or "euler_xyz", {}
  if args.format == "hdf5":
    from controlvla_jax.data import hdf5

    ds = hdf5.Robomimic(args.src, args.filter_key)
    mapping, ranges = hdf5.default_mapping(ds)
    return ds, mapping, "quat_xyzw", ranges
  from controlvla_jax.data import episode_files

  ds = episode_files.EpisodeFiles(args.src)
  return ds, ds.default_mapping(), "euler_xyz", {}


def _slice(text: str | None) -> slice | None:
  if not text:
    return None
  try:
    parts = [int(p) if p.strip() else None for p in text.split(":")]
  except ValueError:
    raise UserError(f"--episodes {text}: expected I:J, e.g. 0:20") from None
  return slice(*parts) if len(parts) > 1 else slice(parts[0], parts[0] + 1)


def _size(text: str | None):
  if not text:
    return None
  try:
    h, w = (int(v) for v in text.split(","))
  except ValueError:
    raise UserError(f"--image-size {text}: expected H,W, e.g. 180,320") from None
  return h, w


def print_mapping(ds, mapping: dict, opts, where: str) -> None:
  from controlvla_jax.data import convert

  print(f"{where} holds:")
  for key, text in ds.describe().items():
    print(f"  {key:<40} {text}")
  print("mapping (change any line with --map FIELD=KEY):")
  for field in convert.FIELDS:
    source = mapping.get(field)
    note = ""
    if field in ("pose", "target_pose") and source:
      note = f"  rotation {opts.rotation}"
    if field in opts.ranges:
      note = f"  open {opts.ranges[field][0]:g} -> 0, closed {opts.ranges[field][1]:g} -> 1"
    default = {"target_pose": "the next observed pose", "gripper_command": "gripper (default)"}
    shown = source or ("MISSING" if field in convert.REQUIRED else default.get(field, "none"))
    print(f"  {field:<16} <- {shown}{note}")


def write_example(out: str | pathlib.Path, episodes: int = 6, size: int = 32) -> pathlib.Path:
  """Made-up episodes (a square that moves toward a second one) and their masks in out/masks/,
  two objects ("cube", "bowl"): the layout `controlvla masks --provider files` reads."""
  import numpy as np

  from controlvla_jax.objects import files as mask_files

  out = pathlib.Path(out)
  out.mkdir(parents=True, exist_ok=True)
  r = np.random.default_rng(0)
  for i in range(episodes):
    T = 14 + i
    t = np.arange(T, dtype=np.float64)[:, None]
    pose = np.concatenate(
      [0.4 + 0.01 * t, 0.02 * t, 0.2 - 0.005 * t, np.pi + 0 * t, 0 * t, 0.05 * t], 1
    )
    masks = np.zeros((T, 2, size, size), np.uint8)
    for k in range(T):
      x = 2 + k
      masks[k, 0, 4:10, x : x + 6] = 1  # the cube, moving
      masks[k, 1, 20:28, 18:28] = 1  # the bowl, still
    image = r.integers(0, 60, (T, size, size, 3), dtype=np.uint8)
    image[masks[:, 0] == 1] = (200, 40, 40)
    image[masks[:, 1] == 1] = (40, 40, 200)
    np.savez(
      out / f"episode_{i:03d}.npz",
      image=image,
      cartesian_position=pose,
      gripper_position=(t > T / 2).astype(np.float64),
      instruction="put the cube in the bowl",
    )
    mask_files.save_episode(out / "masks", i, masks, names=["cube", "bowl"])
  return out


def run(args: argparse.Namespace) -> int:
  from controlvla_jax.data import convert

  if args.format == "example":
    out = write_example(args.src)
    print(f"wrote 6 example episodes to {out} and their masks to {out / 'masks'}")
    return 0
  if not args.dry_run and not (args.data_dir and args.name):
    raise UserError(
      "give --data-dir and --name (or --dry-run)", "e.g. --data-dir data --name my_demos"
    )
  if not args.dry_run:
    target = pathlib.Path(args.data_dir) / args.name / "1.0.1"  # the writer's version
    if target.exists() and not args.overwrite:
      raise UserError(f"dataset {target} already exists", "--overwrite replaces it")
  ds, mapping, rotation, ranges = open_source(args)
  mapping = {**mapping, **convert.parse_map(args.map)}
  opts = convert.Options(
    rotation=args.rotation or rotation,
    ranges={**ranges, **convert.parse_ranges(args.range)},
    instruction=args.instruction,
    image_size=_size(args.image_size),
  )
  print_mapping(ds, mapping, opts, args.src)
  missing = [f for f in convert.REQUIRED if f not in mapping]
  if missing:
    raise UserError(
      f"no source for {', '.join(missing)} was found by name",
      f"name it: --map {missing[0]}=KEY (a key listed above)",
    )
  if args.dry_run:
    return 0
  from controlvla_jax.commands import output

  output.load_tensorflow(getattr(args, "verbose", False))
  keys = {k for s in mapping.values() for k in convert.source_keys(s)}
  t0 = time.perf_counter()
  out, n = convert.write(
    ds.episodes(keys, _slice(args.episodes)),
    mapping,
    opts,
    args.data_dir,
    args.name,
    description=f"converted from {args.format} {args.src}",
    overwrite=args.overwrite,
  )
  print(f"wrote {n} episodes to {out} in {time.perf_counter() - t0:.1f} s")
  return 0
