"""The study's tables, from its trial lines alone: the selections and counts every table pools,
the per-arm table with its tests (studies/significance.py), the pilot and its decision, the
generalization and data-scaling tables, the compute-matched curve, the prior check; and which
figures the report links (`figures`, drawn by studies/plots.py)."""

from __future__ import annotations

import collections
import statistics
from typing import NamedTuple

from controlvla_jax.sim.evaluate import wilson_interval
from controlvla_jax.studies import losses, significance
from controlvla_jax.studies.cells import cell_run
from controlvla_jax.studies.study_config import budget, slug
from controlvla_jax.studies.variants import (
  BASELINE,
  BASELINE_LABEL,
  FLOW_PAIR,
  LABELS,
  MATCHED,
  label,
)


def select(rows: list[dict], stage: str = "main", perturbation=None, **where) -> list[dict]:
  """The trials of one stage and perturbation (None: in-domain) matching `where`."""
  return [
    r
    for r in rows
    if r["stage"] == stage
    and r["perturbation"] == perturbation
    and all(r[k] == v for k, v in where.items())
  ]


def counts(rows: list[dict], *keys: str) -> dict[tuple, tuple[int, int]]:
  """(values of `keys`) -> (successes, trials)."""
  acc: dict[tuple, list[int]] = collections.defaultdict(lambda: [0, 0])
  for r in rows:
    k = tuple(r[key] for key in keys)
    acc[k][0] += bool(r["success"])
    acc[k][1] += 1
  return {k: (v[0], v[1]) for k, v in acc.items()}


def rate_cell(k: int, n: int) -> str:
  if not n:
    return "-"
  lo, hi = wilson_interval(k, n)
  return f"{k}/{n} = {k / n:.0%} [{lo:.0%}, {hi:.0%}]"


def pooled(rows: list[dict]) -> dict[tuple, tuple[int, int]]:
  """(task, demos, variant) -> (successes, trials) of the in-domain main trials, seeds pooled."""
  return counts(select(rows), "task", "demos", "variant")


def arm_table(study, rows: list[dict], task: str, demos: int) -> str:
  mine = select(rows, task=task, demos=demos)
  by_seed = counts(mine, "variant", "seed")
  total = counts(mine, "variant")
  seeds = sorted({r["seed"] for r in mine})
  head = "| arm | " + " | ".join(f"seed {s}" for s in seeds) + " | pooled [95% CI] | train s |"
  lines = [head, "|" + " --- |" * (len(seeds) + 3)]
  for v in study.variants_for(task):
    if (v,) not in total:
      continue
    per = [by_seed.get((v, s), (0, 0)) for s in seeds]
    secs = sorted({r["train_s"] for r in mine if r["variant"] == v and r["train_s"]})
    train = f"{statistics.mean(secs):.0f}" if secs else "-"
    lines.append(
      f"| {label(v)} | "
      + " | ".join(f"{k}/{n}" if n else "-" for k, n in per)
      + f" | {rate_cell(*total[(v,)])} | {train} |"
    )
  return "\n".join(lines)


def tests_table(rows: list[dict], task: str, demos: int, perturbation=None) -> str:
  mine = select(rows, task=task, demos=demos, perturbation=perturbation)
  if len({r["variant"] for r in mine}) < 2 or "controlvla" not in {r["variant"] for r in mine}:
    return "(ControlVLA and at least one other arm are needed for a test.)"
  return significance.comparison_table(significance.compare(mine, task, "controlvla", perturbation))


def flow_lines(rows: list[dict], task: str, demos: int) -> list[str]:
  """The flow head's own question, beside the protocol's tests: does the object branch help on
  the flow-matching head (the paper's ControlVLA@pi0 against pi0)? One comparison, not part of
  the Holm family above; [] until both flow arms have trials."""
  mine = [r for r in select(rows, task=task, demos=demos) if r["variant"] in FLOW_PAIR]
  if {r["variant"] for r in mine} != set(FLOW_PAIR):
    return []
  return [
    "",
    f"On the flow-matching head: {LABELS[FLOW_PAIR[0]]} against {LABELS[FLOW_PAIR[1]]}, the "
    "same test on the seeds both have (a secondary comparison, outside the Holm family above; "
    "with one comparison its Holm p is the CMH p).",
    "",
    significance.comparison_table(significance.compare(mine, task, FLOW_PAIR[0])),
  ]


def pilot_table(study, rows: list[dict]) -> str:
  mine = select(rows, stage="pilot")
  c = counts(mine, "task", "train_steps")
  steps = sorted(study.pilot_steps)
  lines = [
    "| task | " + " | ".join(f"{s} steps" for s in steps) + " |",
    "|" + " --- |" * (len(steps) + 1),
  ]
  for t in study.pilot_tasks:
    lines.append(f"| {t} | " + " | ".join(rate_cell(*c.get((t, s), (0, 0))) for s in steps) + " |")
  return "\n".join(lines)


def pilot_decision(study, rows: list[dict], window: float = 0.10, band=(0.15, 0.70)):
  """The protocol's rules applied to the pilot (configs/sim_study.py): B is the smallest budget
  whose success, pooled over every pilot task, is within `window` of the best budget's (where
  more steps stop helping the baseline); the tasks are those whose success at B lies in `band`,
  in the pilot's order. -> (B, tasks), or None while a pilot task or budget has no trials."""
  c = counts(select(rows, stage="pilot"), "task", "train_steps")
  steps = sorted(study.pilot_steps)
  if any((t, s) not in c for t in study.pilot_tasks for s in steps):
    return None

  def pooled_at(s):
    return sum(c[(t, s)][0] for t in study.pilot_tasks) / sum(
      c[(t, s)][1] for t in study.pilot_tasks
    )

  best = max(pooled_at(s) for s in steps)
  budget = next(s for s in steps if pooled_at(s) >= best - window)
  tasks = [
    t for t in study.pilot_tasks if band[0] <= c[(t, budget)][0] / c[(t, budget)][1] <= band[1]
  ]
  return budget, tasks


def generalization_table(study, rows: list[dict]) -> str:
  task, demos = study.eval_tasks[0], study.demos[0]
  conds = [None, *study.perturbations]
  c = {p: counts(select(rows, task=task, demos=demos, perturbation=p), "variant") for p in conds}
  head = "| arm | " + " | ".join(p or "in-domain" for p in conds) + " |"
  lines = [head, "|" + " --- |" * (len(conds) + 1)]
  for v in study.variants:
    if (v,) in c[None]:
      lines.append(
        f"| {label(v)} | " + " | ".join(rate_cell(*c[p].get((v,), (0, 0))) for p in conds) + " |"
      )
  return "\n".join(lines)


def scaling_table(study, rows: list[dict]) -> str:
  """The data-scaling cells as numbers: per demo count, each scaling arm's per-seed and pooled
  counts, and the first arm (ControlVLA) against the second on the seeds both have: the paired
  difference, the seed-stratified CMH p and Holm's p over the demo counts (a family of its own,
  beside the main table's). A demo count without both arms shows its counts only."""
  task, (ref, *others) = study.scaling_task, study.scaling_variants
  seeds = list(study.seeds)
  arms = [ref, *others]
  head = "| demos | " + " | ".join(f"{label(v)}: per seed, pooled" for v in arms)
  head += f" | {label(ref)} - {label(others[0])} [95% CI] | CMH p | Holm p |"
  lines = [head, "|" + " --- |" * (len(arms) + 4)]
  tests, cells = {}, {}
  for d in study.scaling_demos:
    mine = [r for r in select(rows, task=task, demos=d) if r["variant"] in arms]
    if not mine:  # a demo count not run yet has no row
      continue
    by_seed, total = counts(mine, "variant", "seed"), counts(mine, "variant")
    cells[d] = [
      ", ".join(f"{k}" if n else "-" for k, n in (by_seed.get((v, s), (0, 0)) for s in seeds))
      + f"; {rate_cell(*total.get((v,), (0, 0)))}"
      for v in arms
    ]
    pair = [r for r in mine if r["variant"] in (ref, others[0])]
    if {r["variant"] for r in pair} == {ref, others[0]}:
      tests[d] = significance.compare(pair, task, ref)[0]
  adjusted = significance.holm({str(d): t.p_value for d, t in tests.items()})
  for d in cells:
    t = tests.get(d)
    test = (
      f"{100 * t.difference:+.1f} pp [{100 * t.diff_low:+.1f}, {100 * t.diff_high:+.1f}] "
      f"| {significance.p_text(t.p_value)} | {significance.p_text(adjusted[str(d)])}"
      if t
      else "- | - | -"
    )
    lines.append(f"| {d} | " + " | ".join(cells[d]) + f" | {test} |")
  return "\n".join(lines)


def matched_curve(study, rows: list[dict]) -> dict:
  """The compute-matched arm's own curve on the main task's test layouts, per curve seed: its
  kept checkpoints (stage "curve") and its final weights, with ControlVLA and the scratch arm
  at B on the same seed and layouts beside it. seed -> {"curve": {step: (k, n)}, arm: (k, n)};
  {} without curve trials."""
  if not study.eval_tasks:
    return {}
  task, demos = study.eval_tasks[0], study.demos[0]
  out = {}
  for seed in study.matched_curve_seeds:
    mine = select(rows, stage="curve", task=task, demos=demos, seed=seed)
    if not mine:
      continue
    curve = {s: kn for (s,), kn in counts(mine, "train_steps").items()}
    final = counts(select(rows, task=task, demos=demos, seed=seed), "variant")
    if (MATCHED,) in final:
      curve[budget(study, MATCHED)] = final[(MATCHED,)]
    out[seed] = {"curve": dict(sorted(curve.items()))}
    out[seed] |= {v: final[(v,)] for v in ("controlvla", BASELINE) if (v,) in final}
  return out


def curve_lines(study, curve: dict) -> list[str]:
  """`matched_curve` as a section: one row per step, a column per curve seed."""
  task, demos = study.eval_tasks[0], study.demos[0]
  seeds = list(curve)
  steps = sorted({s for c in curve.values() for s in c["curve"]})
  total = budget(study, MATCHED)
  lines = [
    f"### The compute-matched baseline's own curve ({task}, {demos} demos, test layouts)",
    "",
    f"{label(MATCHED)}: the checkpoints its run keeps (`matched_curve_steps`; one "
    f"cosine schedule over {total} steps, so an earlier checkpoint has not annealed its "
    f"learning rate) evaluated in-domain on the same {study.trials} test layouts as its final "
    f"weights, beside ControlVLA and {BASELINE_LABEL} at B = {study.finetune_steps} (its own "
    "schedule) on the same seed. Not part of the tests above.",
    "",
    "| steps | " + " | ".join(f"seed {s}" for s in seeds) + " |",
    "|" + " --- |" * (len(seeds) + 1),
  ]
  for step in steps:
    cells = [rate_cell(*curve[s]["curve"].get(step, (0, 0))) for s in seeds]
    lines.append(f"| {step}{' (final)' if step == total else ''} | " + " | ".join(cells) + " |")
  for v in ("controlvla", BASELINE):
    cells = [rate_cell(*curve[s].get(v, (0, 0))) for s in seeds]
    lines.append(f"| {label(v)} at B | " + " | ".join(cells) + " |")
  return lines


def prior_table(rows: list[dict]) -> str:
  c = counts(select(rows, stage="prior"), "task")
  lines = ["| pre-training task | pre-trained policy, held-out layouts |", "| --- | --- |"]
  lines += [f"| {t} | {rate_cell(*kn)} |" for (t,), kn in sorted(c.items())]
  return "\n".join(lines)


class Figure(NamedTuple):
  """One figure the report links: `kind` names its drawing in studies/plots.py, `key` tells
  figures of one kind apart, `name` is its file in the results folder."""

  kind: str
  key: tuple
  name: str
  data: object


def loss_seeds(study, task: str, demos: int) -> dict[str, dict[int, list]]:
  """variant -> {seed: kept loss curve} of one (task, demos)'s runs that have one."""
  out = {}
  for v in study.variants_for(task):
    curves = {}
    for seed in study.seeds:
      if curve := losses.kept(study, cell_run(study, task, demos, v, seed).name):
        curves[seed] = curve
    out[v] = curves
  return out


def figures(study, rows: list[dict]) -> dict[tuple, Figure]:
  """(kind, key) -> every figure the rows call for, in the order the report shows them."""
  figs = []
  if study.pilot_tasks:
    pilot = counts(select(rows, stage="pilot"), "task", "train_steps")
    figs.append(Figure("pilot", (), "pilot.png", pilot))
  for task in study.eval_tasks:
    for d in study.demos:
      curves = loss_seeds(study, task, d)
      if select(rows, task=task, demos=d) and any(curves.values()):
        figs.append(Figure("loss", (task, d), f"loss_{slug(task)}_{d}.png", curves))
  if own := matched_curve(study, rows):
    figs.append(Figure("matched_curve", (), "matched_curve.png", own))
  if stats := pooled(rows):
    figs.append(Figure("bars", (), "results.png", stats))
    if study.scaling_task and any(k[0] == study.scaling_task for k in stats):
      figs.append(Figure("scaling", (), "scaling.png", stats))
  return {(f.kind, f.key): f for f in figs}
