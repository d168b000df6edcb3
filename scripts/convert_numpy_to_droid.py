"""Converts your own episodes (one .npz or .h5 file per episode) into a DROID-schema dataset.

Each file holds arrays over the episode's T steps, under these names:
  image               uint8 [T, H, W, 3]   the policy's camera, RGB (stored as wrist_image_left)
  cartesian_position  float [T, 6]         end-effector xyz (m) + extrinsic XYZ Euler angles (rad)
  gripper_position    float [T] or [T, 1]  0 = open .. 1 = closed
optional:
  target_pose         float [T, 6]         the pose commanded at each step, as cartesian_position
                                           (default: the next observed pose; the last repeats)
  gripper_command     float [T] or [T, 1]  the commanded gripper (default: gripper_position)
  exterior_image      uint8 [T, H, W, 3]   a second camera (exterior_image_1_left)
  object_masks        uint8 [T, N, H, W]   masks you already have (else `controlvla masks`)
  instruction         str                  the task in words (default: --instruction)
Every episode needs the same image size. HDF5 files (.h5, .hdf5) need `pip install h5py`.

  python scripts/convert_numpy_to_droid.py my_episodes --data-dir data --name my_demos \
      --instruction "put the cube in the bowl"
  python scripts/convert_numpy_to_droid.py --example my_episodes   # 6 small made-up episodes,
      # and their masks in my_episodes/masks/ (the layout `controlvla masks --provider files` reads)

The dataset is written through controlvla_jax/data/writer.py to <data-dir>/<name>/1.0.1/, in
episode file order; `controlvla stats`, `masks`, `pretrain` and `finetune` read it by name.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

SUFFIXES = (".npz", ".h5", ".hdf5")


def read_file(path: pathlib.Path) -> dict:
  """The arrays of one episode file, by name."""
  if path.suffix == ".npz":
    with np.load(path) as f:
      return {k: f[k] for k in f.files}
  try:
    import h5py
  except ImportError:
    sys.exit(f"{path}: reading HDF5 needs `pip install h5py`")
  with h5py.File(path, "r") as f:
    return {k: (f[k].asstr()[()] if f[k].dtype.kind in "OS" else f[k][()]) for k in f.keys()}


def to_episode(arrays: dict, source: str, instruction: str) -> dict:
  """One episode in DROID's nested layout (what data/writer.py writes)."""
  missing = [k for k in ("image", "cartesian_position", "gripper_position") if k not in arrays]
  if missing:
    raise SystemExit(
      f"{source}: missing {', '.join(missing)} (see the list at the top of this script)"
    )
  pose = np.asarray(arrays["cartesian_position"], np.float64).reshape(-1, 6)
  T = len(pose)
  grip = np.asarray(arrays["gripper_position"], np.float64).reshape(T, 1)
  target = np.asarray(
    arrays.get("target_pose", np.concatenate([pose[1:], pose[-1:]])), np.float64
  ).reshape(T, 6)
  command = np.asarray(arrays.get("gripper_command", grip), np.float64).reshape(T, 1)
  obs = {
    "wrist_image_left": np.asarray(arrays["image"], np.uint8),
    "cartesian_position": pose,
    "gripper_position": grip,
  }
  if "exterior_image" in arrays:
    obs["exterior_image_1_left"] = np.asarray(arrays["exterior_image"], np.uint8)
  if "object_masks" in arrays:
    obs["object_masks"] = (np.asarray(arrays["object_masks"]) != 0).astype(np.uint8)
  text = str(arrays["instruction"]) if "instruction" in arrays else instruction
  steps = {
    "observation": obs,
    "action": np.concatenate([target, command], 1),
    "action_dict": {"cartesian_position": target, "gripper_position": command},
    "language_instruction": text,
  }
  return {"steps": steps, "episode_metadata": {"file_path": source}}


def convert(
  src: pathlib.Path, data_dir: str, name: str, instruction: str, overwrite: bool = False
) -> pathlib.Path:
  from controlvla_jax.commands import output
  from controlvla_jax.data import writer

  output.configure(verbose=False)
  output.load_tensorflow(verbose=False)
  files = sorted(p for p in src.iterdir() if p.suffix in SUFFIXES)
  if not files:
    raise SystemExit(f"no episode files ({', '.join(SUFFIXES)}) in {src}")
  first = read_file(files[0])
  image_shape = np.shape(first["image"])[1:]
  masks = np.shape(first.get("object_masks", np.zeros((0, 0, 1, 1))))
  episodes = (to_episode(read_file(p), p.name, instruction) for p in files)
  out = writer.write_dataset(
    episodes,
    data_dir,
    name,
    image_shape=image_shape,
    num_objects=masks[1] if "object_masks" in first else 0,
    mask_shape=masks[2:] if "object_masks" in first else None,
    description=f"converted from {src.name}",
    overwrite=overwrite,
  )
  print(f"wrote {len(files)} episodes to {out}")
  return out


def write_example(out: pathlib.Path, episodes: int = 6, size: int = 32) -> None:
  """Made-up episodes (a square that moves toward a second one) and their masks, two objects."""
  from controlvla_jax.objects import files as mask_files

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
  print(f"wrote {episodes} example episodes to {out} and their masks to {out / 'masks'}")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("episodes", help="folder of episode files (.npz, .h5)")
  p.add_argument("--data-dir", help="TFDS data_dir to write into")
  p.add_argument("--name", help="dataset name, e.g. my_demos")
  p.add_argument("--instruction", default="", help="the task in words, for files without one")
  p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
  p.add_argument("--example", action="store_true", help="write example episodes into EPISODES")
  args = p.parse_args(argv)
  if args.example:
    write_example(pathlib.Path(args.episodes))
    return 0
  if not (args.data_dir and args.name):
    p.error("give --data-dir and --name (or --example)")
  convert(pathlib.Path(args.episodes), args.data_dir, args.name, args.instruction, args.overwrite)
  return 0


if __name__ == "__main__":
  sys.exit(main())
