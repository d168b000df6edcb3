"""Training-loss curves kept with a study's results: `<results>/loss/<run>.jsonl` (step and loss
only, small), copied from a run's metrics.jsonl while its folder exists, so that the curve
outlives the run (another machine, an emptied runs/)."""

from __future__ import annotations

import json
import pathlib

from controlvla_jax.studies.cells import cell_run
from controlvla_jax.studies.grid import read
from controlvla_jax.studies.study_config import StudyConfig


def kept_path(study: StudyConfig, run_name: str) -> pathlib.Path:
  return study.results / "loss" / f"{run_name}.jsonl"


def keep(study: StudyConfig, run: pathlib.Path) -> None:
  """Copies the step and loss of `run`'s metrics.jsonl to `kept_path` (nothing without them)."""
  metrics = run / "metrics.jsonl"
  if not metrics.exists():
    return
  kept = kept_path(study, run.name)
  kept.parent.mkdir(parents=True, exist_ok=True)
  lines = [json.dumps({"step": r["step"], "loss": r["loss"]}) for r in read(metrics) if "loss" in r]
  kept.write_text("".join(line + "\n" for line in lines))


def keep_all(study: StudyConfig) -> None:
  """`keep` for every run of the main tables' cells (each held-out task and demo count)."""
  for task in study.eval_tasks:
    for demos in study.demos:
      for v in study.variants_for(task):
        for seed in study.seeds:
          keep(study, cell_run(study, task, demos, v, seed))


def kept(study: StudyConfig, run_name: str) -> list[tuple[int, float]]:
  """(step, training loss) of a run, from its kept copy; [] without one."""
  return [(r["step"], r["loss"]) for r in read(kept_path(study, run_name))]
