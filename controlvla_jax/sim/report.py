"""The study's report, from its trials file alone: RESULTS.md with the pilot curve, the prior
check, per task the arms' per-seed counts and pooled rates with 95% Wilson intervals, the
seed-stratified tests of ControlVLA against every other arm (sim/stats.py), the generalization
table, the data-scaling curve, training-loss curves, rollout videos and the commands.

`write` regenerates all of it; `controlvla study --config NAME --report` does only that.
"""

from __future__ import annotations

import collections
import json
import math
import pathlib
import re
import statistics

from controlvla_jax.sim.evaluate import wilson_interval

LABELS = {
  "controlvla": "ControlVLA (`full` mode)",
  "no_object_branch": "w/o object-centric (`full`)",
  "no_zero_init": "w/o zero init (`full`)",
  "branch_no_pretrain": "w/o pre-training (`full`)",
  "dp_scratch": "Diffusion Policy, scratch",
  "branch_only": "ControlVLA, gradient-masked `branch` preset (branch only trains)",
  "dp_scratch_matched": "Diffusion Policy, scratch, pre-training's steps + B (compute-matched)",
  "controlvla_flow": "ControlVLA, flow-matching head (`full`; the paper's ControlVLA@pi0)",
  "flow_no_object_branch": "flow-matching head w/o object-centric (`full`)",
}


def label(variant: str) -> str:
  return LABELS.get(variant, variant)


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
  from controlvla_jax.sim import stats

  mine = select(rows, task=task, demos=demos, perturbation=perturbation)
  if len({r["variant"] for r in mine}) < 2 or "controlvla" not in {r["variant"] for r in mine}:
    return "(ControlVLA and at least one other arm are needed for a test.)"
  return stats.comparison_table(stats.compare(mine, task, "controlvla", perturbation))


FLOW_PAIR = ("controlvla_flow", "flow_no_object_branch")


def flow_lines(rows: list[dict], task: str, demos: int) -> list[str]:
  """The flow head's own question, beside the protocol's tests: does the object branch help on
  the flow-matching head (the paper's ControlVLA@pi0 against pi0)? One comparison, not part of
  the Holm family above; [] until both flow arms have trials."""
  from controlvla_jax.sim import stats

  mine = [r for r in select(rows, task=task, demos=demos) if r["variant"] in FLOW_PAIR]
  if {r["variant"] for r in mine} != set(FLOW_PAIR):
    return []
  return [
    "",
    f"On the flow-matching head: {LABELS[FLOW_PAIR[0]]} against {LABELS[FLOW_PAIR[1]]}, the "
    "same test on the seeds both have (a secondary comparison, outside the Holm family above; "
    "with one comparison its Holm p is the CMH p).",
    "",
    stats.comparison_table(stats.compare(mine, task, FLOW_PAIR[0])),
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
  from controlvla_jax.sim import stats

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
      tests[d] = stats.compare(pair, task, ref)[0]
  adjusted = stats.holm({str(d): t.p_value for d, t in tests.items()})
  for d in cells:
    t = tests.get(d)
    test = (
      f"{100 * t.difference:+.1f} pp [{100 * t.diff_low:+.1f}, {100 * t.diff_high:+.1f}] "
      f"| {stats.p_text(t.p_value)} | {stats.p_text(adjusted[str(d)])}"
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
  from controlvla_jax.sim import study as study_lib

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
    if (study_lib.MATCHED,) in final:
      curve[study_lib.budget(study, study_lib.MATCHED)] = final[(study_lib.MATCHED,)]
    out[seed] = {"curve": dict(sorted(curve.items()))}
    out[seed] |= {v: final[(v,)] for v in ("controlvla", study_lib.BASELINE) if (v,) in final}
  return out


def curve_lines(study, curve: dict) -> list[str]:
  """`matched_curve` as a section: one row per step, a column per curve seed."""
  from controlvla_jax.sim import study as study_lib

  task, demos = study.eval_tasks[0], study.demos[0]
  seeds = list(curve)
  steps = sorted({s for c in curve.values() for s in c["curve"]})
  total = study_lib.budget(study, study_lib.MATCHED)
  lines = [
    f"### The compute-matched baseline's own curve ({task}, {demos} demos, test layouts)",
    "",
    f"{label(study_lib.MATCHED)}: the checkpoints its run keeps (`matched_curve_steps`; one "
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
  for v in ("controlvla", study_lib.BASELINE):
    cells = [rate_cell(*curve[s].get(v, (0, 0))) for s in seeds]
    lines.append(f"| {label(v)} at B | " + " | ".join(cells) + " |")
  return lines


def prior_table(rows: list[dict]) -> str:
  c = counts(select(rows, stage="prior"), "task")
  lines = ["| pre-training task | pre-trained policy, held-out layouts |", "| --- | --- |"]
  lines += [f"| {t} | {rate_cell(*kn)} |" for (t,), kn in sorted(c.items())]
  return "\n".join(lines)


def videos(study) -> list[str]:
  root = study.results / "videos"
  if not root.exists():
    return []
  return [str(p.relative_to(study.results)) for p in sorted(root.glob("*/*.gif"))]


def _caps(study, rows: list[dict]) -> str:
  if study.eval_max_steps:
    return f"at most {study.eval_max_steps} steps"
  from controlvla_jax.sim import study as study_lib

  caps = []
  for task in dict.fromkeys(r["task"] for r in rows):
    cap = study_lib.max_steps(study, task)
    want = math.ceil(2.5 * study_lib.longest_demo(study, task))
    caps.append(f"{task} {cap}" + (f" (2.5x: {want})" if want > cap else ""))
  return (
    f"at most 2.5x the longest episode of the task's few-shot collection and at most "
    f"Meta-World's episode limit of {study_lib.EPISODE_LIMIT} ({', '.join(caps)}) steps"
  )


def _timing(rows: list[dict]) -> str:
  if not rows:
    return ""
  per_trial = statistics.median(r["eval_s_per_trial"] for r in rows)
  load = statistics.median(r["load"] for r in rows)
  return f"median {per_trial:.1f} s per trial, median load {load:.1f} at evaluation"


def markdown(study, rows: list[dict], wall_s: float | None, prefix: str = "") -> str:
  """The report; image and video links are relative to the results folder, behind `prefix`."""
  from controlvla_jax.sim import plots

  out = study.results
  pre = f"{len(study.pretrain_tasks)} tasks x {study.pretrain_episodes} demos"
  budget = (
    f"B = {study.finetune_steps} steps"
    if study.eval_tasks
    else "B (from the pilot; not chosen yet)"
  )
  md = [
    f"Study `{study.name}`: {study.camera} camera, {study.image_size} px; fine-tuning mode of "
    f"every arm as labelled (`full` = the paper's recipe). Pre-training: {pre}, "
    f"{study.pretrain_steps} steps ({study.pretrain_config}). Every arm: the same budget "
    f"{budget} at batch {study.batch_size} "
    f"(the compute-matched arm: {study.pretrain_steps} + B); training seeds "
    f"{list(study.seeds)}; {study.trials} held-out test layouts per seed, the same for every arm "
    f"(paired); final EMA weights; {_caps(study, rows)} per trial, actions 0..7 "
    f"of each chunk executed. Rates pool the seeds, with 95% Wilson intervals. Trials: "
    f"`{prefix}trials.jsonl`.",
  ]
  if wall_s is not None:
    md[-1] += f" This invocation ran {wall_s / 60:.1f} min."
  if study.eval_tasks:
    md += ["", progress_line(study, rows)]
  if study.pilot_tasks:
    fig = plots.pilot(study, counts(select(rows, stage="pilot"), "task", "train_steps"), out)
    md += [
      "",
      "### Pilot: the from-scratch baseline on validation layouts",
      "",
      f"{BASELINE_LABEL} trained as the study trains it ({study.pilot_demos} demos, seeds "
      f"{list(study.pilot_seeds)}), evaluated at each budget on {study.pilot_trials} validation "
      f"layouts (disjoint from the demos and the test layouts).",
      "",
      pilot_table(study, rows),
      "",
      f"![pilot]({prefix}{fig.name})",
    ]
    decision = pilot_decision(study, rows)
    if decision:
      budget, tasks = decision
      md += [
        "",
        f"The protocol's rules give B = {budget} steps and the tasks "
        f"{', '.join(tasks) or '(none in range)'} (baseline success in [15%, 70%] at B, the "
        "main task first)."
        + (
          f" The study runs B = {study.finetune_steps} on {', '.join(study.eval_tasks)}."
          if study.eval_tasks
          else ""
        ),
      ]
  if select(rows, stage="prior"):
    md += ["", "### Prior check", "", prior_table(rows)]
  if line := prior_line(study, rows, prefix):
    md += ["", line]
  if line := data_line(study, rows, prefix):
    md += ["", line]
  for task in study.eval_tasks:
    for d in study.demos:
      if not select(rows, task=task, demos=d):
        continue
      md += [
        "",
        f"### {task}, {d} demos",
        "",
        arm_table(study, rows, task, d),
        "",
        "ControlVLA against each arm: Cochran-Mantel-Haenszel test stratified by training seed, "
        "Holm-adjusted over the arms; the difference's interval is a bootstrap over seeds and "
        "paired layouts.",
        "",
        tests_table(rows, task, d),
        *flow_lines(rows, task, d),
        "",
        rerun_hint(study, [f"{task}/{d}/*/*"]),
      ]
      loss = plots.loss_curves(study, task, d, out)
      if loss:
        md += ["", f"![training loss]({prefix}{loss.name})"]
  if own := matched_curve(study, rows):
    fig = plots.matched_curve(study, own, out / "matched_curve.png")
    md += ["", *curve_lines(study, own), "", f"![compute-matched curve]({prefix}{fig.name})"]
  stats = pooled(rows)
  if stats:
    bars = plots.bars(study, stats, out / "results.png")
    md += ["", f"![success rates]({prefix}{bars.name})"]
  main = study.eval_tasks and select(rows, task=study.eval_tasks[0], demos=study.demos[0])
  if study.perturbations and main:
    md += [
      "",
      f"### Generalization without retraining ({study.eval_tasks[0]}, {study.demos[0]} demos)",
      "",
      "The same test layouts with the task objects recoloured (`object_color`) and the table "
      "recoloured (`table_color`), sim/perturb.py.",
      "",
      generalization_table(study, rows),
    ]
  if study.scaling_task and any(k[0] == study.scaling_task for k in stats):
    curve = plots.scaling(study, stats, out / "scaling.png")
    md += [
      "",
      f"### Data scaling ({study.scaling_task})",
      "",
      f"![data scaling]({prefix}{curve.name})",
      "",
      f"In-domain, {study.trials} paired test layouts per seed; per-seed successes of "
      f"{study.trials}, then pooled with 95% intervals. The test is ControlVLA against the "
      "scratch baseline at each demo count, on the seeds both have (Holm over the demo counts, a "
      "family of its own).",
      "",
      scaling_table(study, rows),
      "",
      rerun_hint(study, scaling_patterns(study)),
    ]
  if vids := videos(study):
    md += ["", "Rollout videos (first seed): " + ", ".join(f"[{v}]({prefix}{v})" for v in vids)]
  if study.eval_tasks:
    md += ["", replay_line(study)]
  if table := rerun_table(study):
    md += ["", "### Reruns", "", table]
  md += ["", f"Timing: {_timing(select(rows))}." if select(rows) else ""]
  return "\n".join(md).rstrip() + "\n"


BASELINE_LABEL = LABELS["dp_scratch"]


def progress_line(study, rows: list[dict]) -> str:
  """Whether every cell of the study has its trials, and if not, how many have."""
  from controlvla_jax.sim import study as study_lib

  done = {study_lib.cell_key(r) for r in rows}
  cells = study_lib.cells(study)
  finished = sum(study_lib.cell_done(study, c, done) for c in cells)
  if finished == len(cells):
    return f"All {len(cells)} cells (task, demos, arm, seed) are done."
  return (
    f"**Partial: {finished} of {len(cells)} cells (task, demos, arm, seed) are done.** The run "
    "goes on; every table below pools the seeds finished so far (a missing seed shows as `-`), "
    "so read it as a state, not a result."
  )


def prior_line(study, rows: list[dict], prefix: str = "") -> str:
  """Which pre-trained weights the pre-trained arms started from (the `prior` of their lines)."""
  from controlvla_jax.sim import priors, study as study_lib

  pre = [r for r in rows if r.get("pretrained") or r["stage"] == "prior"]
  if not pre:
    return ""
  by_prior = {}
  for r in pre:
    by_prior.setdefault(r.get("prior"), set()).add(study_lib.cell_key(r)[:5])
  kept = {}
  for head in ("diffusion", "flow"):
    record = priors.kept_dir(study.results, head) / priors.RECORD
    if record.exists():
      kept[json.loads(record.read_text())["fingerprint"]] = head
  parts = []
  for fp, cells in sorted(by_prior.items(), key=lambda kv: (kv[0] is None, str(kv[0]))):
    n = len({c[1:] for c in cells if c[0] != "prior"})
    what = f"{n} cell{'s' if n != 1 else ''}" + (
      " and the prior check" if any(c[0] == "prior" for c in cells) else ""
    )
    if fp is None:
      parts.append(
        f"{what} started from an earlier run of the same pre-training, not kept (their lines "
        "have no `prior`)"
      )
    elif fp in kept:
      parts.append(
        f"{what} from the kept {kept[fp]} prior `{fp}` "
        f"(`{prefix}priors/{kept[fp]}/`, sim/priors.py)"
      )
    else:
      parts.append(f"{what} from the prior `{fp}`, not kept")
  return "Pre-trained weights: " + "; ".join(parts) + "."


def data_line(study, rows: list[dict], prefix: str = "") -> str:
  """Which recorded data the cells trained on (the `data` of their lines, `study.check_data`)."""
  from controlvla_jax.sim import study as study_lib

  if not study_lib.data_path(study).exists():
    return ""
  cells = {}
  for r in rows:
    if r["stage"] == "main":
      cells.setdefault(study_lib.cell_key(r)[1:5], set()).add(r.get("data"))
  named = sum(None not in v for v in cells.values())
  sets = json.loads(study_lib.data_path(study).read_text())
  episodes = sum(len(v) for v in sets.values())
  line = (
    f"Data: `{prefix}data.json` records the digest of each of the {episodes} collected episodes "
    f"({len(sets)} sets; sim/staging.py), and a study that collects again warns where its data "
    f"differs. {named} of {len(cells)} cells' lines name the fingerprint of their training set "
    "(`data`)"
  )
  return line + (", the earlier ones have none." if named < len(cells) else ".")


def scaling_patterns(study) -> list[str]:
  """The `--rerun` patterns of the data-scaling cells: a whole demo count where the main table
  does not have it (its cells are the scaling arms'), else the scaling arms at that count."""
  task = study.scaling_task
  return [
    p
    for d in study.scaling_demos
    for p in (
      [f"{task}/{d}/{v}/*" for v in study.scaling_variants]
      if d in study.demos
      else [f"{task}/{d}/*/*"]
    )
  ]


def rerun_hint(study, patterns: list[str]) -> str:
  """The command that trains a section's cells again and compares their trials with these."""
  quoted = " ".join(f"'{p}'" for p in patterns)
  return (
    f"Reproduce: `controlvla study --config {study.name} --rerun {quoted}` trains each of "
    "these cells again (a pre-trained arm from the kept prior) and compares every in-domain "
    "trial with the committed one (the table of reruns below)."
  )


def rerun_table(study) -> str:
  """The cells trained again by `--rerun`, trial by trial against the committed trials."""
  from controlvla_jax.sim import rerun

  records = rerun.read(study)
  if not records:
    return ""
  lines = [
    "`controlvla study --config NAME --rerun TASK/DEMOS/ARM/SEED` trains a done cell again "
    "from the command alone and evaluates it on the same layouts and sampler noise.",
    "",
    "| cell | trials equal (success and length) | successes, committed | successes, rerun "
    "| prior (data), committed -> rerun | load |",
    "| --- | --- | --- | --- | --- | --- |",
  ]
  for r in records:
    equal = f"{r['same']}/{r['trials']}" if r["exact"] else "- (the noise was not seeded)"
    prior = f"{', '.join(r['prior']['committed'])} -> {r['prior']['replayed']}"
    if "data" in r:  # reruns before the data was recorded have none
      prior += f"; data {', '.join(r['data']['committed'])} -> {r['data']['replayed']}"
    lines.append(
      f"| {'/'.join(map(str, r['cell']))} | {equal} | {r['committed_successes']}/{r['trials']} "
      f"| {r['replayed_successes']}/{r['trials']} | {prior} | {r.get('load', '-')} |"
    )
  return "\n".join(lines)


def replay_line(study) -> str:
  """How to replay one trial of the trials file with a video (rows with a `noise_seed`)."""
  from controlvla_jax.sim import study as study_lib

  task = study.eval_tasks[0]
  run = study_lib.cell_run(study, task, study.demos[0], "controlvla", 0)
  caps = ", ".join(f"{t} {study_lib.max_steps(study, t)}" for t in study.eval_tasks)
  return (
    "Replay any trial whose row has a `noise_seed` (the same rollout, with a video): "
    f"`controlvla eval --run {run} --task {task} --layout <layout_seed> "
    f"--max-steps {study_lib.max_steps(study, task)} --video-dir <dir>`, adding "
    "`--perturbation <perturbation>` for a perturbed row; the run directory is "
    f"`<task>_<demos>_<variant>_s<seed>`, the rollout cap per task: {caps}."
  )


def write(study, wall_s: float | None = None) -> pathlib.Path:
  """Writes <results>/RESULTS.md (and the study's section of `study.results_md`)."""
  from controlvla_jax.sim import study as study_lib

  rows = study_lib.read_trials(study_lib.trials_path(study))
  title = f"# Meta-World few-shot study `{study.name}` ({study.camera} camera)\n\n"
  path = study.results / "RESULTS.md"
  path.write_text(title + markdown(study, rows, wall_s))
  if study.results_md:
    prefix = str(study.results.relative_to(pathlib.Path(study.results_md).parent)) + "/"
    replace_section(pathlib.Path(study.results_md), study.name, markdown(study, rows, None, prefix))
  return path


def replace_section(path: pathlib.Path, name: str, body: str) -> None:
  """Replaces the text between `<!-- study:NAME -->` and `<!-- /study:NAME -->` in `path`."""
  begin, end = f"<!-- study:{name} -->", f"<!-- /study:{name} -->"
  text = path.read_text()
  if begin not in text or end not in text:
    raise ValueError(f"{path} has no {begin} ... {end} section for the study's report")
  pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
  path.write_text(pattern.sub(lambda _: f"{begin}\n{body}{end}", text))
