"""The study's trials file: `<results_dir>/trials.jsonl`, one line per rollout, appended when its
cell's evaluation ends (`trial_rows` lists the fields). The report reads nothing else of a cell.
"""

from __future__ import annotations

import pathlib

from controlvla_jax.sim import evaluate, smoothness
from controlvla_jax.studies import grid as grid_lib
from controlvla_jax.studies.study_config import StudyConfig
from controlvla_jax.studies.variants import VARIANTS


def trials_path(study: StudyConfig) -> pathlib.Path:
  return study.results / "trials.jsonl"


def cell_key(row: dict) -> tuple:
  """What identifies one evaluation: every trial of it shares this."""
  return (
    row["stage"],
    row["task"],
    row["demos"],
    row["variant"],
    row["seed"],
    row["perturbation"],
    row["train_steps"],
  )


def trials(study: StudyConfig) -> grid_lib.Grid:
  """The study's trials file as a grid of evaluations (`cell_key`)."""
  return grid_lib.Grid(trials_path(study), cell_key)


def read_trials(study: StudyConfig) -> list[dict]:
  return trials(study).rows()


def trial_rows(study: StudyConfig, key: tuple, res, layout_base: int, extra: dict) -> list[dict]:
  """One dict per rollout: study, stage, task, camera, demos, variant, mode, seed, trial,
  layout seed, the noise seed of its first query (None: drawn by the server), success, steps,
  the trajectory's smoothness (sim/smoothness.py FIELDS: jerk, jerk_achieved, seam_jump_mm,
  seams, time_to_success), perturbation (None in-domain), the checkpoint's step, and the
  cell's timing (`extra`)."""
  stage, task, demos, variant, seed, perturbation, train_steps = key
  v = VARIANTS.get(variant)
  base = {
    "study": study.name,
    "stage": stage,
    "task": task,
    "camera": study.camera,
    "demos": demos,
    "variant": variant,
    "mode": v.mode if v else "pretrain",
    "pretrained": v.pretrained if v else None,
    "seed": seed,
    "perturbation": perturbation,
    "train_steps": train_steps,
  }
  return [
    {
      **base,
      "trial": i,
      "layout_seed": evaluate.layout_seed(seed, i, layout_base),
      "noise_seed": t.noise_seed,
      "success": t.success,
      "steps": t.steps,
      **{f: getattr(t, f) for f in smoothness.FIELDS},
      **extra,
    }
    for i, t in enumerate(res.trials)
  ]


def reruns_path(study: StudyConfig) -> pathlib.Path:
  """The comparisons of `controlvla study --rerun` (studies/rerun.py), one line per rerun."""
  return study.results / "reruns.jsonl"


def read_reruns(study: StudyConfig) -> list[dict]:
  return grid_lib.read(reruns_path(study))
