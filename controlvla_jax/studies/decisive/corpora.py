"""The decisive study's data, under `<out_dir>/data`: one corpus per distinct (tasks, episodes)
of its priors, every episode with its own randomized appearance and corner2 (or the study's
second camera) as the exterior view; one set per check task (its corpus episodes, for the
single-task scratch runs); and the canonical few-shot sets of every setting, per camera.

The largest corpus is collected; a smaller one whose tasks and episodes it holds is made of
the same staged episodes (hard links into its own staging folder: the same layout seeds and
appearance draws, sim/appearance.py `episode_appearance`), and so are the check tasks' sets.
Every corpus manifest is checked for the graded test conditions (`check_corpus`)."""

from __future__ import annotations

import json
import os
import pathlib
import shutil

from controlvla_jax.errors import UserError
from controlvla_jax.studies.decisive.schema import DecisiveConfig, Prior
from controlvla_jax.studies.study_config import slug


def data_dir(study: DecisiveConfig) -> pathlib.Path:
  return pathlib.Path(study.out_dir) / "data"


def corpus_name(prior: Prior) -> str:
  return f"corpus_{len(prior.tasks)}x{prior.episodes}"


def fewshot_name(study: DecisiveConfig, task: str, camera: str) -> str:
  """A task's set: `fewshot_<task>` on the first camera (and for a check task, whose corpus
  episodes hold both cameras), `fewshot_<task>_<camera>` on another."""
  if camera == study.cameras[0] or task in study.prior_check_tasks:
    return f"fewshot_{slug(task)}"
  return f"fewshot_{slug(task)}_{camera}"


def _settings(study: DecisiveConfig, camera: str, appearance: str):
  from controlvla_jax.sim import camera as camera_lib, collect  # MuJoCo: where data is made

  second = study.cameras[1] if len(study.cameras) > 1 else camera_lib.DEFAULT_EXTERIOR
  exterior = second if camera == camera_lib.WRIST_CAMERA else camera_lib.DEFAULT_EXTERIOR
  limit = study.collect_max_steps or max(study.eval_max_steps, 200)
  return collect.Settings(
    camera=camera,
    image_size=study.image_size,
    exterior_camera=exterior,
    max_steps=limit,
    appearance=appearance,
  )


def _sets(study: DecisiveConfig) -> list[tuple[str, tuple[str, ...], int, str, str]]:
  """(name, tasks, episodes, camera, appearance) of every set, the largest corpus first."""
  corpora = {corpus_name(p): (p.tasks, p.episodes) for p in study.priors}
  order = sorted(corpora, key=lambda n: -len(corpora[n][0]) * corpora[n][1])
  first = study.cameras[0]
  out = [(n, *corpora[n], first, "random") for n in order]
  most = max((p.episodes for p in study.priors), default=0)
  out += [
    (fewshot_name(study, t, first), (t,), most, first, "random") for t in study.prior_check_tasks
  ]
  demos: dict[str, int] = {}
  for s in (*study.settings, *study.spare_settings):
    demos[s.task] = max(demos.get(s.task, 0), s.demos)
  for camera in study.cameras:
    out += [
      (fewshot_name(study, t, camera), (t,), d, camera, "canonical") for t, d in demos.items()
    ]
  return out


def collect_all(study: DecisiveConfig) -> None:
  """Collects (or resumes) every set (see the module doc) and checks the corpora."""
  from controlvla_jax.sim import collect, staging

  root = data_dir(study)
  sets = _sets(study)
  source = None  # the largest random-appearance set, whose staged episodes the others share
  for name, tasks, episodes, camera, look in sets:
    manifest = root / f"{name}.collection.json"
    if (
      manifest.exists()
      and len(json.loads(manifest.read_text())["episodes"]) >= len(tasks) * episodes
    ):
      source = source or (name, tasks, episodes, look)
      continue
    if look == "random" and source and set(tasks) <= set(source[1]) and episodes <= source[2]:
      src, dst = root / f"{source[0]}.staging", root / f"{name}.staging"
      for t in tasks:
        for k in range(episodes):
          seed = study.collect_seed + k
          _link(staging.episode_path(src, t, seed), staging.episode_path(dst, t, seed))
    settings = _settings(study, camera, look)
    collect.collect(
      tasks, episodes, study.collect_seed, str(root), name, settings, workers=study.workers
    )
    source = source or (name, tasks, episodes, look)
  for name, *_, look in sets:
    if look == "random":
      check_corpus(root / f"{name}.collection.json")


def _link(src: pathlib.Path, dst: pathlib.Path) -> None:
  if dst.exists() or not src.exists():
    return
  dst.parent.mkdir(parents=True, exist_ok=True)
  try:
    os.link(src, dst)
  except OSError:  # another file system: a copy
    shutil.copy2(src, dst)


def collected(study: DecisiveConfig) -> bool:
  """Whether every set has its manifest (shard 0 is done collecting)."""
  return all((data_dir(study) / f"{n}.collection.json").exists() for n, *_ in _sets(study))


def check_corpus(manifest: pathlib.Path) -> None:
  """Refuses (UserError) a corpus one of whose recorded episode appearances comes within reach
  of a graded test condition (sim/appearance.py `conflicts`), or that was not drawn per episode."""
  from controlvla_jax.sim import appearance

  m = json.loads(manifest.read_text())
  if m["settings"].get("appearance") != "random":
    raise UserError(f"{manifest}: the corpus was collected without randomized appearance")
  for e in m["episodes"]:
    if found := appearance.conflicts(appearance.Appearance.from_json(e["appearance"])):
      raise UserError(
        f"{manifest}: episode {e['task']} seed {e['seed']} holds a test condition: {found[0]}",
        "the graded test conditions are kept out of every corpus (sim/appearance.py)",
      )


def set_fingerprint(study: DecisiveConfig, name: str) -> str | None:
  """The fingerprint of one set's episodes (studies/datasets.py), for the trial lines."""
  from controlvla_jax.studies import datasets

  manifest = data_dir(study) / f"{name}.collection.json"
  return datasets.data_fingerprint(datasets.set_digests(manifest)) if manifest.exists() else None
