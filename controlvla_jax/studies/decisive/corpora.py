"""The decisive study's data, under `<out_dir>/data`: one corpus per distinct (tasks, episodes)
of its priors, every episode with its own randomized appearance and corner2 (or the study's
second camera) as the exterior view; one set per check task (its corpus episodes, for the
single-task scratch runs); and the canonical few-shot sets of every setting, per camera.

Collected in the order the cells need them, each set written (dataset, manifest, and for a
corpus or check set its appearance check `check_corpus`) as soon as its episodes are staged: the
few-shot sets first (small; the from-scratch selection cells need nothing else), then the
corpora smallest first, then the check tasks' sets. A corpus or check set that the largest
corpus holds is staged in the largest's staging folder (its episodes not staged yet, in the
set's order) and made of those episodes (hard links into its own staging folder), so every such
set has the same layout seeds and appearance draws (sim/appearance.py `episode_appearance`) as
the largest. A set's manifest exists only once the set is complete: a cell's data are there once
its set's manifest is (`has_data`)."""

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
  """(name, tasks, episodes, camera, appearance) of every set, in collection order (the module
  doc)."""
  demos: dict[str, int] = {}
  for s in (*study.settings, *study.spare_settings):
    demos[s.task] = max(demos.get(s.task, 0), s.demos)
  out = [
    (fewshot_name(study, t, camera), (t,), d, camera, "canonical")
    for camera in study.cameras
    for t, d in demos.items()
  ]
  corpora = {corpus_name(p): (p.tasks, p.episodes) for p in study.priors}
  first = study.cameras[0]
  order = sorted(corpora, key=lambda n: len(corpora[n][0]) * corpora[n][1])
  out += [(n, *corpora[n], first, "random") for n in order]
  most = max((p.episodes for p in study.priors), default=0)
  return out + [
    (fewshot_name(study, t, first), (t,), most, first, "random") for t in study.prior_check_tasks
  ]


def collect_all(study: DecisiveConfig) -> None:
  """Collects (or resumes) every set in order, writes and checks each once staged (the module
  doc); a corpus or check set holding a graded test condition stops it (UserError)."""
  from controlvla_jax.sim import collect, staging

  root = data_dir(study)
  sizes = {corpus_name(p): (p.tasks, p.episodes) for p in study.priors}
  pool = max(sizes, key=lambda n: len(sizes[n][0]) * sizes[n][1], default=None)  # the largest
  for name, tasks, episodes, camera, look in _sets(study):
    manifest = root / f"{name}.collection.json"
    if not _complete(manifest, len(tasks) * episodes):
      settings = _settings(study, camera, look)
      held = pool and set(tasks) <= set(sizes[pool][0]) and episodes <= sizes[pool][1]
      if look == "random" and held:
        items = [(t, study.collect_seed + k) for t in tasks for k in range(episodes)]
        src = collect.stage_episodes(items, str(root), pool, settings, study.workers)
        for t, seed in items:
          dst = staging.episode_path(root / f"{name}.staging", t, seed)
          _link(staging.episode_path(src, t, seed), dst)
      collect.collect(
        tasks, episodes, study.collect_seed, str(root), name, settings, workers=study.workers
      )
    if look == "random":
      check_corpus(manifest)


def _complete(manifest: pathlib.Path, episodes: int) -> bool:
  return manifest.exists() and len(json.loads(manifest.read_text())["episodes"]) >= episodes


def _link(src: pathlib.Path, dst: pathlib.Path) -> None:
  if dst.exists() or not src.exists():
    return
  dst.parent.mkdir(parents=True, exist_ok=True)
  try:
    os.link(src, dst)
  except OSError:  # another file system: a copy
    shutil.copy2(src, dst)


def cell_set(study: DecisiveConfig, cell) -> str:
  """The set a cell (studies/decisive/plan.py `Cell`) trains on: a prior cell's corpus, else its
  run's few-shot set (a prior check's: its task's check set)."""
  if cell.stage == "prior":
    return corpus_name(next(p for p in study.priors if p.name == cell.prior))
  return fewshot_name(study, cell.run.task, cell.run.camera)


def has_data(study: DecisiveConfig, cell) -> bool:
  """Whether the cell's set is collected (its manifest is written once the set is complete)."""
  return (data_dir(study) / f"{cell_set(study, cell)}.collection.json").exists()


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
