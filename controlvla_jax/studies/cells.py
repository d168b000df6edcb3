"""The study's cells, in the order they run, and the evaluations each one holds.

A cell is one fine-tuning run and its evaluations: (task, demos, variant, seed). The order is seed
by seed (a stopped study has every arm of its first seeds), the main task's arms, the other
tasks', then the data-scaling cells not already among them; the arms of another action head than
the diffusion head (their own pre-training) come last. An evaluation is named by its `key`
(studies/trials.py: stage, task, demos, variant, seed, perturbation, train steps).
"""

from __future__ import annotations

import fnmatch
import pathlib
from typing import NamedTuple

from controlvla_jax.errors import UserError
from controlvla_jax.studies.study_config import StudyConfig, budget, slug
from controlvla_jax.studies.variants import MATCHED, VARIANTS


class Cell(NamedTuple):
  task: str
  demos: int
  variant: str
  seed: int


def cells(study: StudyConfig) -> list[Cell]:
  """Every fine-tune + evaluation the study runs, in order (see the module doc)."""
  out = []
  for s in study.seeds:
    for t in study.eval_tasks:
      out += [Cell(t, d, v, s) for d in study.demos for v in study.variants_for(t)]
  if study.scaling_task:
    out += [
      Cell(study.scaling_task, d, v, s)
      for s in study.seeds
      for d in study.scaling_demos
      for v in study.scaling_variants
    ]
  out = list(dict.fromkeys(out))
  return sorted(out, key=lambda c: VARIANTS[c.variant].head != "diffusion")  # stable


def cell_run(study: StudyConfig, task: str, demos: int, variant: str, seed: int) -> pathlib.Path:
  """The run folder of one cell: <out_dir>/runs/<task>_<demos>_<variant>_s<seed>."""
  return pathlib.Path(study.out_dir) / "runs" / f"{slug(task)}_{demos}_{variant}_s{seed}"


def perturbed(study: StudyConfig, task: str, demos: int) -> tuple[str, ...]:
  """The perturbations a cell is also evaluated under: the main task at the first demo count."""
  main = study.eval_tasks and task == study.eval_tasks[0] and demos == study.demos[0]
  return study.perturbations if main else ()


def curve_steps(study: StudyConfig, cell: tuple) -> tuple[int, ...]:
  """The steps at which `cell` is evaluated besides its last: the compute-matched arm's curve on
  the main task for `matched_curve_seeds`, () for any other cell."""
  task, demos, variant, seed = cell
  main = bool(study.eval_tasks) and task == study.eval_tasks[0] and demos in study.demos
  ours = variant == MATCHED and seed in study.matched_curve_seeds and main
  return tuple(study.matched_curve_steps) if ours else ()


def cell_keys(study: StudyConfig, cell: tuple) -> list[tuple]:
  """The evaluations of one cell (in-domain, then each perturbation, then its curve's steps), as
  trial keys (studies/trials.py)."""
  task, demos, variant, seed = cell
  return [
    ("main", task, demos, variant, seed, p, budget(study, variant))
    for p in (None, *perturbed(study, task, demos))
  ] + [("curve", task, demos, variant, seed, None, s) for s in curve_steps(study, cell)]


def cell_done(study: StudyConfig, cell: tuple, done: set) -> bool:
  """Whether every evaluation of `cell` is among `done` (the keys of the trials file)."""
  return all(key in done for key in cell_keys(study, cell))


def cell_name(cell: tuple) -> str:
  """A cell as `--only` and `--rerun` spell it: task/demos/variant/seed."""
  return "/".join(str(x) for x in cell)


def select(study: StudyConfig, only: tuple[str, ...] = (), flag: str = "--only") -> list[Cell]:
  """The cells, in `cells` order, whose `cell_name` matches one of the glob patterns `only` (all
  of them without any), e.g. "*/*/controlvla_flow/*": a shard that runs some arms first. A
  pattern that matches no cell is an error that lists the cells."""
  every = cells(study)
  if not only:
    return every
  unmatched = [p for p in only if not any(fnmatch.fnmatchcase(cell_name(c), p) for c in every)]
  if unmatched:
    names = "\n  ".join(cell_name(c) for c in every)
    raise UserError(
      f"{flag} {' '.join(unmatched)} matches none of the study's cells",
      f"give glob patterns over task/demos/variant/seed, e.g. '*/*/controlvla_flow/*'; the "
      f"cells are:\n  {names}",
    )
  return [c for c in every if any(fnmatch.fnmatchcase(cell_name(c), p) for p in only)]
