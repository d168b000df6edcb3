"""The per-episode staging folder that makes collection resumable.

Layout, next to the dataset folder `<out_dir>/<name>/`:

  <out_dir>/<name>.staging/settings.json          what every staged episode was recorded with
  <out_dir>/<name>.staging/<task>/seed_000007.npz   one demo (`expert.Demo` fields)

An episode is named by its task and layout seed. It is written to a temporary file and renamed,
so a file that exists is complete: a collection that stops (Ctrl-C, a crash) restarts where it
was, skipping staged episodes. Staged episodes are kept after the dataset is written, so a later
run with more episodes or tasks adds to them; delete the folder to start over. Settings that
change what an episode contains (camera, image size, ...) must match the staged ones, or the run
stops with an error.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib

import numpy as np

from controlvla_jax.sim import expert


def episode_path(staging: pathlib.Path, task: str, seed: int) -> pathlib.Path:
  return staging / task / f"seed_{seed:06d}.npz"


DEFAULTS = {"appearance": "canonical"}  # settings newer than some staged folders, as they were


def check_settings(staging: pathlib.Path, settings: dict) -> None:
  """Records the settings of a new staging folder, or checks them against an existing one."""
  path = staging / "settings.json"
  if path.exists():
    old = {**DEFAULTS, **json.loads(path.read_text())}  # settings added since count as default
    diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
    if diff:
      raise ValueError(
        f"{staging} holds episodes recorded with other settings "
        f"(staged, requested): {diff}; use another --name or delete that folder"
      )
    return
  staging.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(settings, indent=2, sort_keys=True))


def save(path: pathlib.Path, demo: expert.Demo) -> None:
  """Writes a demo atomically (temporary file, then rename)."""
  path.parent.mkdir(parents=True, exist_ok=True)
  arrays = {f"observation/{k}": v for k, v in demo.observation.items()}
  arrays.update(
    action=demo.action,
    delta=demo.delta,
    reward=demo.reward,
    seed=np.int64(demo.seed),
    success=np.bool_(demo.success),
    task=np.str_(demo.task),
  )
  tmp = path.with_name(path.name + ".tmp.npz")
  np.savez_compressed(tmp, **arrays)
  os.replace(tmp, path)


def load(path: pathlib.Path) -> expert.Demo:
  with np.load(path) as f:
    observation = {k.split("/", 1)[1]: f[k] for k in f.files if k.startswith("observation/")}
    return expert.Demo(
      str(f["task"]),
      int(f["seed"]),
      bool(f["success"]),
      observation,
      f["action"],
      f["delta"],
      f["reward"],
    )


def digest(path: pathlib.Path) -> str:
  """A fingerprint of a staged episode's contents (every array's name, dtype, shape and bytes;
  not the file's, whose compression may differ): two machines that record the same demo give
  the same digest, so a study can tell whether its data is the data its results were made on."""
  h = hashlib.sha256()
  with np.load(path) as f:
    for name in sorted(f.files):
      a = np.ascontiguousarray(f[name])
      h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
      h.update(a.tobytes())
  return h.hexdigest()[:16]
