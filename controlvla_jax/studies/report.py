"""The study's report, from its results folder alone: the trials file, and beside it the reruns,
the kept priors' records, the data record and the demo lengths (no run folder, no dataset). It
composes RESULTS.md: the pilot curve, the prior check, per task the arms' per-seed counts and
pooled rates with 95% Wilson intervals, the seed-stratified tests of ControlVLA against every
other arm (studies/tables.py), the generalization table, the data-scaling curve, links to the
figures (drawn by studies/plots.py, a separate step), rollout videos and the commands.

`write` writes the Markdown; `controlvla study --config NAME --report` draws the figures and
writes it.
"""

from __future__ import annotations

import json
import math
import pathlib
import re
import statistics

from controlvla_jax.studies import cells as cells_lib, datasets, priors
from controlvla_jax.studies.cells import cell_done, cell_run
from controlvla_jax.studies.study_config import StudyConfig
from controlvla_jax.studies.tables import (
  arm_table,
  curve_lines,
  figures,
  flow_lines,
  generalization_table,
  pilot_decision,
  pilot_table,
  prior_table,
  scaling_table,
  select,
  tests_table,
)
from controlvla_jax.studies.trials import cell_key, read_reruns, read_trials
from controlvla_jax.studies.variants import BASELINE_LABEL


def demo_lengths(study: StudyConfig) -> dict[str, int]:
  path = datasets.demo_lengths_path(study)
  return json.loads(path.read_text()) if path.exists() else {}


def rollout_cap(study: StudyConfig, task: str) -> int:
  """The cap the study's rollouts on `task` ran under (studies/datasets.py `max_steps`)."""
  if study.eval_max_steps:
    return study.eval_max_steps
  return datasets.cap(study, demo_lengths(study)[task])


def videos(study) -> list[str]:
  root = study.results / "videos"
  if not root.exists():
    return []
  return [str(p.relative_to(study.results)) for p in sorted(root.glob("*/*.webm"))]


def _caps(study, rows: list[dict]) -> str:
  if study.eval_max_steps:
    return f"at most {study.eval_max_steps} steps"
  caps = []
  lengths = demo_lengths(study)
  for task in dict.fromkeys(r["task"] for r in rows):
    cap = rollout_cap(study, task)
    want = math.ceil(2.5 * lengths[task])
    caps.append(f"{task} {cap}" + (f" (2.5x: {want})" if want > cap else ""))
  return (
    f"at most 2.5x the longest episode of the task's few-shot collection and at most "
    f"Meta-World's episode limit of {datasets.EPISODE_LIMIT} ({', '.join(caps)}) steps"
  )


def _timing(rows: list[dict]) -> str:
  if not rows:
    return ""
  per_trial = statistics.median(r["eval_s_per_trial"] for r in rows)
  load = statistics.median(r["load"] for r in rows)
  return f"median {per_trial:.1f} s per trial, median load {load:.1f} at evaluation"


def _intro(study, rows: list[dict], wall_s: float | None, prefix: str) -> list[str]:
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
  return md


def _pilot(study, rows: list[dict], figs: dict, prefix: str) -> list[str]:
  md = [
    "",
    "### Pilot: the from-scratch baseline on validation layouts",
    "",
    f"{BASELINE_LABEL} trained as the study trains it ({study.pilot_demos} demos, seeds "
    f"{list(study.pilot_seeds)}), evaluated at each budget on {study.pilot_trials} validation "
    f"layouts (disjoint from the demos and the test layouts).",
    "",
    pilot_table(study, rows),
    "",
    f"![pilot]({prefix}{figs[('pilot', ())].name})",
  ]
  if decision := pilot_decision(study, rows):
    budget, tasks = decision
    ran = f" The study runs B = {study.finetune_steps} on {', '.join(study.eval_tasks)}."
    md += [
      "",
      f"The protocol's rules give B = {budget} steps and the tasks "
      f"{', '.join(tasks) or '(none in range)'} (baseline success in [15%, 70%] at B, the "
      "main task first)." + (ran if study.eval_tasks else ""),
    ]
  return md


def _arms(study, rows: list[dict], figs: dict, prefix: str) -> list[str]:
  """Per (task, demos) with trials: the arms' table, the tests, the loss curves."""
  md = []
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
      if loss := figs.get(("loss", (task, d))):
        md += ["", f"![training loss]({prefix}{loss.name})"]
  return md


def _scaling(study, rows: list[dict], figs: dict, prefix: str) -> list[str]:
  return [
    "",
    f"### Data scaling ({study.scaling_task})",
    "",
    f"![data scaling]({prefix}{figs[('scaling', ())].name})",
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


def markdown(study, rows: list[dict], wall_s: float | None, prefix: str = "") -> str:
  """The report; image and video links are relative to the results folder, behind `prefix`."""
  figs = figures(study, rows)
  md = _intro(study, rows, wall_s, prefix)
  if study.pilot_tasks:
    md += _pilot(study, rows, figs, prefix)
  if select(rows, stage="prior"):
    md += ["", "### Prior check", "", prior_table(rows)]
  if line := prior_line(study, rows, prefix):
    md += ["", line]
  if line := data_line(study, rows, prefix):
    md += ["", line]
  md += _arms(study, rows, figs, prefix)
  if own := figs.get(("matched_curve", ())):
    md += ["", *curve_lines(study, own.data), "", f"![compute-matched curve]({prefix}{own.name})"]
  if bars := figs.get(("bars", ())):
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
  if ("scaling", ()) in figs:
    md += _scaling(study, rows, figs, prefix)
  if vids := videos(study):
    md += ["", "Rollout videos (first seed): " + ", ".join(f"[{v}]({prefix}{v})" for v in vids)]
  if study.eval_tasks:
    md += ["", replay_line(study)]
  if table := rerun_table(study):
    md += ["", "### Reruns", "", table]
  md += ["", f"Timing: {_timing(select(rows))}." if select(rows) else ""]
  return "\n".join(md).rstrip() + "\n"


def progress_line(study, rows: list[dict]) -> str:
  """Whether every cell of the study has its trials, and if not, how many have."""
  done = {cell_key(r) for r in rows}
  every = cells_lib.cells(study)
  finished = sum(cell_done(study, c, done) for c in every)
  if finished == len(every):
    return f"All {len(every)} cells (task, demos, arm, seed) are done."
  return (
    f"**Partial: {finished} of {len(every)} cells (task, demos, arm, seed) are done.** The run "
    "goes on; every table below pools the seeds finished so far (a missing seed shows as `-`), "
    "so read it as a state, not a result."
  )


def prior_line(study, rows: list[dict], prefix: str = "") -> str:
  """Which pre-trained weights the pre-trained arms started from (the `prior` of their lines)."""
  pre = [r for r in rows if r.get("pretrained") or r["stage"] == "prior"]
  if not pre:
    return ""
  by_prior = {}
  for r in pre:
    by_prior.setdefault(r.get("prior"), set()).add(cell_key(r)[:5])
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
        f"(`{prefix}priors/{kept[fp]}/`, studies/priors.py)"
      )
    else:
      parts.append(f"{what} from the prior `{fp}`, not kept")
  return "Pre-trained weights: " + "; ".join(parts) + "."


def data_line(study, rows: list[dict], prefix: str = "") -> str:
  """Which recorded data the cells trained on (the `data` of their lines, `study.check_data`)."""
  if not datasets.data_path(study).exists():
    return ""
  cells = {}
  for r in rows:
    if r["stage"] == "main":
      cells.setdefault(cell_key(r)[1:5], set()).add(r.get("data"))
  named = sum(None not in v for v in cells.values())
  sets = json.loads(datasets.data_path(study).read_text())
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
  records = read_reruns(study)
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
  task = study.eval_tasks[0]
  run = cell_run(study, task, study.demos[0], "controlvla", 0)
  caps = ", ".join(f"{t} {rollout_cap(study, t)}" for t in study.eval_tasks)
  return (
    "Replay any trial whose row has a `noise_seed` (the same rollout, with a video): "
    f"`controlvla eval --run {run} --task {task} --layout <layout_seed> "
    f"--max-steps {rollout_cap(study, task)} --video-dir <dir>`, adding "
    "`--perturbation <perturbation>` for a perturbed row; the run directory is "
    f"`<task>_<demos>_<variant>_s<seed>`, the rollout cap per task: {caps}."
  )


def write(study, wall_s: float | None = None) -> pathlib.Path:
  """Writes <results>/RESULTS.md (and the study's section of `study.results_md`); the figures it
  links are studies/plots.py's `write`."""
  rows = read_trials(study)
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
