"""Scripted-expert demonstrations of Meta-World tasks, written as a DROID-schema RLDS dataset.

Outputs, all under `out_dir`:
  <name>/<version>/              the TFDS dataset (`data/writer.py`), read by `data/rlds.py`
  <name>.collection.json         the manifest: settings, cameras, per-task instruction and mask
                                 objects, and per episode its task, layout seed, success, length
                                 and the digest of its arrays
  <name>.staging/                one .npz per episode (`staging.py`): what makes runs resumable

Episode k of a task is laid out by seed `seed + k` (`MetaWorldEnv.reset`), so `--seed 1000` gives
layouts disjoint from the default `--seed 0` for held-out evaluation. Failed expert episodes are
kept, with "failure" in their file_path as DROID does; the input pipeline's `success_only` drops
them. Tasks with fewer objects than the dataset's N get all-zero ("not visible") mask channels.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Sequence

import numpy as np

from controlvla_jax.sim import (
  appearance,
  camera as camera_lib,
  expert,
  staging,
  tasks as task_lib,
  workers as workers_lib,
)


@dataclasses.dataclass(frozen=True)
class Settings:
  """What every episode of one dataset is recorded with (checked against staged episodes)."""

  camera: str = camera_lib.WRIST_CAMERA  # policy camera: masks come from it (see MetaWorldEnv)
  image_size: int = 64  # S: images and masks are S x S
  exterior_camera: str = camera_lib.DEFAULT_EXTERIOR  # third-person view if `camera` is the wrist
  max_steps: int = 500  # episode length limit (Meta-World's own)
  extra_steps: int = 5  # steps recorded after the first success
  # "canonical" (the scene as Meta-World draws it) or "random": each episode's own draw of
  # object hues, table texture and lights (sim/appearance.py), a function of its layout seed and
  # recorded with it in the manifest; the graded test conditions are never drawn
  appearance: str = "canonical"


def collect(
  task_names: Sequence[str],
  episodes: int,
  seed: int,
  out_dir: str,
  name: str,
  settings: Settings = Settings(),
  workers: int = 2,
  version: str = "1.0.1",
  overwrite: bool = True,
) -> dict:
  """Collects (or resumes) demos, writes the dataset and the manifest; returns the manifest."""
  from controlvla_jax.data import writer

  root = pathlib.Path(out_dir)
  items = [(t, seed + k) for t in task_names for k in range(episodes)]
  if not items:
    raise ValueError("nothing to collect: give at least one task and one episode")
  stage = stage_episodes(items, out_dir, name, settings, workers)
  manifest = _manifest(items, stage, settings, name, version)
  specs = {t: task_lib.get(t) for t in task_names}
  demos = (staging.load(staging.episode_path(stage, t, s)) for t, s in items)
  size = settings.image_size
  writer.write_dataset(
    (to_episode(d, specs[d.task], manifest["num_objects"]) for d in demos),
    str(root),
    name,
    version=version,
    image_shape=(size, size, 3),
    num_objects=manifest["num_objects"],
    mask_shape=(size, size),
    description=_description(manifest),
    overwrite=overwrite,
  )
  (root / f"{name}.collection.json").write_text(json.dumps(manifest, indent=2))
  return manifest


def stage_episodes(
  items: Sequence[tuple[str, int]], out_dir: str, name: str, settings: Settings, workers: int = 2
) -> pathlib.Path:
  """Stages (or resumes) the (task, layout seed) `items` in `<name>.staging`, in their order,
  and writes no dataset; returns the staging folder."""
  from controlvla_jax.data import rlds

  rlds.import_tf()  # before any rendering in this process (see sim/camera.py)
  stage = pathlib.Path(out_dir) / f"{name}.staging"
  staging.check_settings(stage, dataclasses.asdict(settings))
  todo = [(t, s) for t, s in items if not staging.episode_path(stage, t, s).exists()]
  if len(todo) < len(items):
    print(f"resuming: {len(items) - len(todo)} of {len(items)} episodes already staged in {stage}")
  workers_lib.run(todo, dataclasses.asdict(settings), stage, workers)
  return stage


def to_episode(demo: expert.Demo, spec: task_lib.TaskSpec, num_objects: int) -> dict:
  """A demo in the writer's (DROID's) nested episode layout, masks padded to `num_objects`."""
  t = demo.length
  obs = dict(demo.observation)
  masks = obs["object_masks"]
  obs["object_masks"] = np.pad(masks, ((0, 0), (0, num_objects - masks.shape[1]), (0, 0), (0, 0)))
  last = np.arange(t) == t - 1
  velocity = np.concatenate([demo.delta[:, :3], np.zeros((t, 3))], axis=1)
  steps = {
    "observation": obs,
    "action": demo.action,
    # DROID's commanded pose and normalized velocity; Meta-World's delta in [-1, 1] is the latter.
    "action_dict": {
      "cartesian_position": demo.action[:, :6],
      "gripper_position": demo.action[:, 6:],
      "cartesian_velocity": velocity,
    },
    "reward": demo.reward,
    "is_first": np.arange(t) == 0,
    "is_last": last,
    "is_terminal": last & demo.success,
    "language_instruction": spec.instruction,
  }
  folder = episode_folder(demo.task, demo.seed, demo.success)
  return {
    "steps": steps,
    "episode_metadata": {"file_path": f"{folder}/trajectory.npz", "recording_folderpath": folder},
  }


def episode_folder(task: str, seed: int, success: bool) -> str:
  """DROID-style recording folder; the pipeline's success filter looks for "success" in it."""
  return f"metaworld/{task}/{'success' if success else 'failure'}/seed_{seed:06d}"


def _manifest(items, stage: pathlib.Path, settings: Settings, name: str, version: str) -> dict:
  episodes = []
  for index, (task, seed) in enumerate(items):
    path = staging.episode_path(stage, task, seed)
    with np.load(path) as f:
      success, length = bool(f["success"]), int(f["action"].shape[0])
    episodes.append(
      {
        "index": index,
        "task": task,
        "seed": seed,
        "success": success,
        "length": length,
        "file_path": f"{episode_folder(task, seed, success)}/trajectory.npz",
        "digest": staging.digest(path),  # the episode's arrays (staging.digest)
        "appearance": appearance.episode_appearance(
          dataclasses.asdict(settings), seed, len(task_lib.get(task).objects)
        ).to_json(),
      }
    )
  specs = {t: task_lib.get(t) for t, _ in items}
  wrist = settings.camera == camera_lib.WRIST_CAMERA
  return {
    "name": name,
    "version": version,
    "settings": dataclasses.asdict(settings),
    "cameras": {
      "wrist_image_left": camera_lib.WRIST_CAMERA,
      "exterior_image_1_left": settings.exterior_camera if wrist else settings.camera,
    },
    "mask_image_key": "wrist_image_left" if wrist else "exterior_image_1_left",
    "num_objects": max(len(s.objects) for s in specs.values()),
    "tasks": {
      t: {
        "instruction": s.instruction,
        "objects": list(s.objects),
        "success_rate": float(np.mean([e["success"] for e in episodes if e["task"] == t])),
      }
      for t, s in specs.items()
    },
    "episodes": episodes,
  }


def _description(manifest: dict) -> str:
  tasks = ", ".join(manifest["tasks"])
  size = manifest["settings"]["image_size"]
  return (
    f"Meta-World v3 scripted-expert demos ({tasks}), {size} px; object masks align with "
    f"{manifest['mask_image_key']}. See {manifest['name']}.collection.json."
  )
