"""Where every cell of a study stands, for `controlvla study --status` and for a shard with a
deadline: the shard that holds it, its state, its newest checkpoint, the evaluations done and an
estimate of the time it still needs."""

from __future__ import annotations

from controlvla_jax.studies import priors
from controlvla_jax.studies.cells import cell_keys, cell_run, select
from controlvla_jax.studies.claims import holder
from controlvla_jax.studies.study_config import StudyConfig, budget
from controlvla_jax.studies.trials import cell_key, read_trials


def _median(xs):
  return sorted(xs)[len(xs) // 2] if xs else None


def _newest_engine(rows: list[dict], field: str) -> list[dict]:
  """The rows measured on the current engine (they carry `field`: the seeds trained together,
  the evaluation's environments), where there are any; all of them else. Cells run before the
  engine changed ran at other rates."""
  return [r for r in rows if r.get(field) is not None] or rows


def measured_rates(rows: list[dict], stages=("main",)) -> tuple[dict, list, dict, list]:
  """Training seconds per step by (variant, demos), and evaluation seconds per trial by task, of
  the finished evaluations of `stages` (those measured on the current engine where there are
  any); each also pooled over all of them. A seed trained in an ensemble counts its share of
  the time."""
  main = [r for r in rows if r["stage"] in stages]
  train_s = {}  # (variant, demos) -> seconds per step of each finished cell
  trained = _newest_engine([r for r in main if r["perturbation"] is None], "train_seeds")
  for r in {cell_key(r): r for r in trained}.values():
    if r.get("train_s"):
      train_s.setdefault((r["variant"], r["demos"]), []).append(r["train_s"] / r["train_steps"])
  trial_s = {}
  for r in {cell_key(r): r for r in _newest_engine(main, "eval_envs")}.values():
    if r.get("eval_s_per_trial"):
      trial_s.setdefault(r["task"], []).append(r["eval_s_per_trial"])
  return (
    train_s,
    [x for v in train_s.values() for x in v],
    trial_s,
    [x for v in trial_s.values() for x in v],
  )


def status(study: StudyConfig, only: tuple[str, ...] = ()) -> list[dict]:
  """Where every cell (of those `select`ed by `only`) stands, in `cells` order: the shard that
  holds it now (`holder`; None), its state ("done"; "evaluating": trained, evaluations missing;
  "training": a checkpoint short of the budget; "pending"), its newest checkpoint, the
  evaluations done, and an estimate of the seconds it still needs from the cells already
  measured (None until one has been): the median training time of finished cells of the same
  variant and demo count (of any, scaled by the budget, where there is none), scaled by the
  steps left, plus the median evaluation time per trial on its task times the trials left."""
  rows = read_trials(study)
  done = {cell_key(r) for r in rows}
  train_s, per_step_any, trial_s, trial_any = measured_rates(rows)
  out = []
  for cell in select(study, only):
    task, demos, variant, seed = cell
    keys = cell_keys(study, cell)
    evals = sum(k in done for k in keys)
    steps = budget(study, variant)
    step = priors.newest_step(cell_run(study, *cell))
    if evals == len(keys):
      state = "done"
    else:
      state = "evaluating" if step >= steps else "training" if step else "pending"
    per_step = _median(train_s.get((variant, demos), per_step_any))
    per_trial = _median(trial_s.get(task, trial_any))
    left = None
    if per_step is not None and per_trial is not None:
      left = max(steps - step, 0) * per_step + (len(keys) - evals) * study.trials * per_trial
    out.append(
      {
        "cell": cell,
        "held_by": None if state == "done" else holder(study, cell),
        "state": state,
        "step": min(step, steps),
        "budget": steps,
        "evaluations": f"{evals}/{len(keys)}",
        "seconds_left": None if state == "done" else left,
      }
    )
  return out


def time_left(seconds_left: list[float | None], shards: int, what: str) -> list[str]:
  """The line of the time left to the cells not done (their estimates, None where a cell has
  none yet), or no line before any estimate: "about 0.3 h of <what> left: about 0.2 h on 2
  shards". The shards share one queue: the work divides, but no faster than its longest cell."""
  known = [s for s in seconds_left if s is not None]
  if not known:
    return []
  wall = max(sum(known) / shards, max(known))
  unknown = len(seconds_left) - len(known)
  extra = f" ({unknown} cells without an estimate yet)" if unknown else ""
  return [
    f"about {sum(known) / 3600:.1f} h of {what} left{extra}: about {wall / 3600:.1f} h on "
    f"{shards} shard{'s' if shards > 1 else ''}"
  ]


def describe_status(study: StudyConfig, shards: int = 1, only: tuple[str, ...] = ()) -> str:
  """`status` as a table of the unfinished cells (of those `only` selects), the work left and the
  wall time it takes `shards` processes that share the queue."""
  cells_ = status(study, only)
  lines = [
    "| held by | task | demos | variant | seed | state | step | evaluations | left, min |",
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for c in cells_:
    if c["state"] == "done":
      continue
    task, demos, variant, seed = c["cell"]
    left = "-" if c["seconds_left"] is None else f"{c['seconds_left'] / 60:.0f}"
    held = "-" if c["held_by"] is None else f"shard {c['held_by']}"
    lines.append(
      f"| {held} | {task} | {demos} | {variant} | {seed} | {c['state']} "
      f"| {c['step']}/{c['budget']} | {c['evaluations']} | {left} |"
    )
  mine = [c for c in cells_ if c["state"] != "done"]
  finished_ = len(cells_) - len(mine)
  which = f" matching {' '.join(only)}" if only else ""
  lines += ["", f"{finished_} of {len(cells_)} cells{which} done, {len(mine)} left."]
  lines += time_left([c["seconds_left"] for c in mine], shards, "work")
  lines.append(
    "(estimates: medians of the finished cells' training and evaluation times, at the loads "
    "they ran under; of the cells run by the current engine, seeds trained together and "
    "environments batched, where there are any)"
  )
  return "\n".join(lines)
