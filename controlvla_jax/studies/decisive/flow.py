"""The decisive study end to end: shard 0 collects the data (studies/decisive/corpora.py), the
sets the first cells need first; every shard (shard 0 once it has collected) takes the planned
cells (studies/decisive/plan.py) from one queue (studies/shard_queue.py `take`) as they become
ready, their data included, each whole, and appends every rollout to
`<results_dir>/trials.jsonl` when its evaluation ends.

A fine-tuning cell: train (or resume) the run with its checkpoints kept every `keep_every`
steps, evaluate each kept checkpoint on validation layouts, and for a main cell select the
tested step from those validation lines alone (studies/decisive/selection.py) and run the test
trials at it, in-domain and under each of its conditions. A prior cell pre-trains (or finds
the kept) prior and evaluates it on its check tasks. The trial lines' fields: `trial_rows`
(studies/trials.py) and `EXTRA`."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time

from controlvla_jax.data import rlds
from controlvla_jax.sim import evaluate
from controlvla_jax.studies import (
  claims,
  grid as grid_lib,
  priors,
  runner,
  runs as study_runs,
  shard_queue,
)
from controlvla_jax.studies.decisive import corpora, decisions, runs, selection, status
from controlvla_jax.studies.decisive.decisions import Index, Run
from controlvla_jax.studies.decisive.plan import (
  Planned,
  cell_done,
  cell_name,
  curve_stage,
  plan,
  ready,
  selected,
)
from controlvla_jax.studies.decisive.schema import DecisiveConfig, check
from controlvla_jax.studies.sweep import VALIDATION_LAYOUTS
from controlvla_jax.studies.trials import trial_rows, trials_path

# Besides `trial_rows`' fields, every line has: prior (the fingerprint; None from scratch),
# prior_name, prior_episodes (0 from scratch), lr, norm, jitter, checkpoint_step (the step whose
# EMA weights ran), selected_on ("validation" on a test line: where its step was chosen),
# data (the training set's fingerprint), train_s, eval_s_per_trial, load.
KEY = ("stage", "task", "demos", "camera", "variant", "prior_name", "lr", "norm", "jitter", "seed",
       "perturbation", "checkpoint_step")  # fmt: skip


def trials_grid(study: DecisiveConfig) -> grid_lib.Grid:
  return grid_lib.Grid(trials_path(study), lambda r: tuple(r[k] for k in KEY))


def run(
  study: DecisiveConfig,
  shard: tuple[int, int] = (0, 1),
  deadline: float | None = None,
  only: tuple[str, ...] = (),
  every_s: float = 60.0,
) -> float:
  """Runs (or resumes) the study, or shard k of n of it (the module doc); returns its wall time."""
  check(study)
  rlds.import_tf()  # before MuJoCo renders in this process (studies/runner.py)
  k, _ = shard
  study.results.mkdir(parents=True, exist_ok=True)
  t0 = time.time()
  if k == 0:
    (study.results / "study.json").write_text(json.dumps(dataclasses.asdict(study), indent=1))
    corpora.collect_all(study)  # the other shards meanwhile take the cells whose data are there
  grid = trials_grid(study)

  def left():
    rows = grid.rows()
    index = Index(study, rows)
    return [p for p in plan(study, rows) if selected(p, only) and not cell_done(study, p, index)]

  def claim_fn(planned):
    name = cell_name(planned.cell).replace("/", "_")
    return claims.claim_at(pathlib.Path(study.out_dir) / "claims" / f"{name}.lock", k)

  need = lambda: {c["planned"]: c["seconds_left"] for c in status.status(study)}
  taken = lambda p: ready(study, p)  # decided, and its data collected
  for planned in shard_queue.take(left, taken, claim_fn, need, deadline, every_s, f"shard {k}"):
    run_cell(study, planned, grid)
  return time.time() - t0


def run_cell(study: DecisiveConfig, planned: Planned, grid: grid_lib.Grid) -> None:
  """One cell whole (the module doc); what its trial lines already hold is not done again."""
  cell = planned.cell
  if cell.stage == "prior":
    prior = runs.prior_of(study, cell.prior)
    kept = runs.pretrain(study, prior)
    for task in study.prior_check_tasks:
      r = decisions.prior_run(prior, task)
      step = priors.final_step(kept)
      _evaluate(study, grid, "prior_check", r, step, None, kept, study.prior_check_trials)
    return
  r = cell.run
  path = runs.train(study, r)
  stage = curve_stage(study, cell)
  n = study.prior_check_trials if cell.stage == "prior_check" else study.validation_trials
  for step in decisions.kept_steps(study):
    _evaluate(study, grid, stage, r, step, None, path, n)
  if cell.stage != "main":
    return
  curve = Index(study, grid.rows()).get(stage, r)  # validation lines only
  step = selection.selected_step(curve)
  done = grid.done()
  todo = [c for c in planned.conditions if _key(r, "main", step, c) not in done]
  if todo:  # one server for the step's conditions
    with evaluate.ServedRun(str(path), step, prefix_modes=()) as url:  # no broker sends one
      for c in todo:
        _evaluate(study, grid, "main", r, step, c, path, study.trials, tested=True, url=url)


def _row(r: Run, stage: str, step: int, perturbation) -> dict:
  return dict(stage=stage, task=r.task, demos=r.demos, camera=r.camera, variant=r.variant,
              prior_name=r.prior, lr=r.lr, norm=r.norm, jitter=r.jitter, seed=r.seed,
              perturbation=perturbation, checkpoint_step=step)  # fmt: skip


def _key(r: Run, stage: str, step: int, perturbation) -> tuple:
  row = _row(r, stage, step, perturbation)
  return tuple(row[k] for k in KEY)


def _evaluate(study, grid, stage: str, r: Run, step, perturbation, path, n, tested=False, url=None):
  """`n` rollouts of `path`'s checkpoint `step` (validation layouts, or the test layouts where
  `tested`; through the server at `url` if given), unless its lines are there; appends them."""
  row = _row(r, stage, step, perturbation)
  if _key(r, stage, step, perturbation) in grid.done():
    return
  view = dataclasses.replace(study, camera=r.camera)
  layouts = evaluate.EVAL_SEED_OFFSET if tested else VALIDATION_LAYOUTS
  length = priors.final_step(path) if r.variant == "prior" else study.run_steps
  key = (stage, r.task, r.demos, r.variant, r.seed, perturbation, length)  # `train_steps`
  first = tested and perturbation is None and r.seed == study.seeds[0] and not r.jitter
  videos = study.results / "videos" / path.name if first and study.num_videos else None
  start = time.time()
  res = runner.evaluate_run(view, key, path, n, layouts, videos=videos, step=step, url=url)
  took = time.time() - start
  extra = {
    **row,
    "study": study.name,
    "prior": priors.fingerprint(runs.prior_ready(study, r.prior)) if r.prior else None,
    "prior_episodes": runs.prior_of(study, r.prior).size if r.prior else 0,
    "selected_on": "validation" if tested else None,
    "data": _data(study, r),
    "train_s": study_runs.train_seconds(path),
    "eval_s_per_trial": round(took / max(n, 1), 2),
    "load": round(os.getloadavg()[0], 2),
  }
  grid.add(trial_rows(view, key, res, layouts, extra))
  print(
    f"{stage} {r.task} {r.demos} {r.camera} {r.variant} {r.prior or 'scratch'} lr {r.lr} "
    f"{r.norm} jitter {r.jitter} seed {r.seed} step {step} {perturbation or ''}: "
    f"{res.successes}/{len(res.trials)} ({took / max(n, 1):.1f} s/trial)",
    flush=True,
  )


def _data(study: DecisiveConfig, r: Run) -> str | None:
  if r.variant == "prior":
    return corpora.set_fingerprint(study, corpora.corpus_name(runs.prior_of(study, r.prior)))
  return corpora.set_fingerprint(study, corpora.fewshot_name(study, r.task, r.camera))
