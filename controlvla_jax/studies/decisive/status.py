"""Where every planned cell of the decisive study stands, for `controlvla study --config
sim_decisive --status` and for a shard with a deadline: the shard that holds it, its state, its
newest checkpoint, its evaluations, and the seconds it still needs at the rates this study has
measured (studies/status.py `measured_rates`: training seconds per step by arm and demos, the
pre-training's by corpus, rollout seconds per trial by task)."""

from __future__ import annotations

import pathlib
import statistics

from controlvla_jax.studies import claims, priors
from controlvla_jax.studies.decisive import corpora, runs
from controlvla_jax.studies.decisive.decisions import CURVE_STAGES, Index, kept_steps
from controlvla_jax.studies.decisive.plan import cell_name, evaluations, plan, selected
from controlvla_jax.studies.decisive.schema import DecisiveConfig, pretrain_steps_for
from controlvla_jax.studies.status import measured_rates, time_left
from controlvla_jax.studies.trials import read_trials


def _median(xs):
  return statistics.median(xs) if xs else None


def _progress(study: DecisiveConfig, planned) -> tuple[int, int, pathlib.Path | None]:
  """(newest step, last step, run folder) of a cell's training."""
  cell = planned.cell
  if cell.stage == "prior":
    prior = runs.prior_of(study, cell.prior)
    total = pretrain_steps_for(study, prior)
    if kept := runs.prior_ready(study, prior.name):
      return total, total, kept
    path = pathlib.Path(study.out_dir) / "runs" / "priors" / prior.name
    return priors.newest_step(path), total, path
  if cell.run.lr is None:  # not chosen yet
    return 0, study.run_steps, None
  path = runs.run_dir(study, cell.run)
  return priors.newest_step(path), study.run_steps, path


def status(study: DecisiveConfig, only: tuple[str, ...] = ()) -> list[dict]:
  """Every planned cell (matching `only`'s globs), in plan order, with its state ("done";
  "evaluating": trained; "training"; "pending"; "waiting": it depends on what is not decided
  yet; "waiting for data": its set is not collected yet), holder, step, evaluations and
  estimated seconds left (None until a rate is measured)."""
  rows = read_trials(study)
  index = Index(study, rows)
  train_s, per_step_any, trial_s, trial_any = measured_rates(rows, ("main", *CURVE_STAGES))
  out = []
  for p in plan(study, rows):
    if not selected(p, only):
      continue
    done, total = evaluations(study, p, index)
    step, steps, path = _progress(study, p)
    if done == total:
      state = "done"
    elif not p.ready:
      state = "waiting"
    elif not corpora.has_data(study, p.cell):
      state = "waiting for data"
    else:
      state = "evaluating" if step >= steps else "training" if step else "pending"
    cell = p.cell
    if cell.stage == "prior":
      prior = runs.prior_of(study, cell.prior)
      rate = train_s.get(("prior", prior.episodes)) or [
        x for (v, _), xs in train_s.items() if v == "prior" for x in xs
      ]
      tasks, per_eval = study.prior_check_tasks, study.prior_check_trials
    else:
      rate = train_s.get((cell.run.variant, cell.run.demos))
      tasks = [cell.run.task]
      per_eval = study.validation_trials
      if cell.stage == "prior_check":
        per_eval = study.prior_check_trials
    per_step = _median(rate or per_step_any)
    per_trial = _median([x for t in tasks for x in trial_s.get(t, [])] or trial_any)
    left = None
    if state != "done" and per_step is not None and per_trial is not None:
      curve = len(kept_steps(study)) if cell.stage != "prior" else total
      trials_left = max(curve - done, 0) * per_eval  # the curve's, then a main cell's tests
      trials_left += (total - max(done, curve)) * study.trials
      left = max(steps - step, 0) * per_step + trials_left * per_trial
    name = cell_name(cell).replace("/", "_")
    held = claims.holder_at(pathlib.Path(study.out_dir) / "claims" / f"{name}.lock")
    out.append(
      {
        "planned": p,
        "cell": cell_name(cell),
        "held_by": None if state == "done" else held,
        "state": state,
        "step": min(step, steps),
        "steps": steps,
        "evaluations": f"{done}/{total}",
        "seconds_left": left,
      }
    )
  return out


def describe_status(study: DecisiveConfig, shards: int = 1, only: tuple[str, ...] = ()) -> str:
  """`status` as a table of the unfinished cells, the work left and the wall time on `shards`."""
  cells = status(study, only)
  lines = [
    "| held by | cell | state | step | evaluations | left, min |",
    "| --- | --- | --- | --- | --- | --- |",
  ]
  mine = [c for c in cells if c["state"] != "done"]
  for c in mine:
    left = "-" if c["seconds_left"] is None else f"{c['seconds_left'] / 60:.0f}"
    held = "-" if c["held_by"] is None else f"shard {c['held_by']}"
    lines.append(
      f"| {held} | {c['cell']} | {c['state']} | {c['step']}/{c['steps']} "
      f"| {c['evaluations']} | {left} |"
    )
  waiting = sum(c["state"] == "waiting" for c in mine)
  data = sum(c["state"] == "waiting for data" for c in mine)
  lines += [
    "",
    f"{len(cells) - len(mine)} of {len(cells)} planned cells done, {len(mine)} left "
    f"({waiting} waiting on decisions not made yet: planned on assumptions, see "
    f"studies/decisive/plan.py; {data} waiting for data shard 0 has not collected yet).",
  ]
  lines += time_left([c["seconds_left"] for c in mine], shards, "process time")
  lines.append(
    "(estimates: medians of this study's measured training seconds per step and rollout seconds "
    "per trial, at the loads they ran under)"
  )
  return "\n".join(lines)
