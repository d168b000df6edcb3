"""The decisive study's report, a pure function of its trial lines (and nothing else): the prior
check, the settings' headroom, the (lr, norm) selection, per question its Holm family, the dose
response, every run's validation curve with its selected step, the retention under the graded
conditions, and per setting and camera the old study's tests. Each table names the command that
reproduces it. On an empty trials file every section says it has not run yet.

`write` writes `<results>/RESULTS.md` and the study's section of `results_md`; the figures are
studies/decisive/plots.py's `write` (a separate step)."""

from __future__ import annotations

import pathlib

from controlvla_jax.studies import report as study_report
from controlvla_jax.studies.decisive import decisions, plots, tables
from controlvla_jax.studies.decisive.decisions import Index
from controlvla_jax.studies.decisive.plan import cell_done, plan
from controlvla_jax.studies.trials import read_trials


def _reproduce(study, only: str = "") -> str:
  line = f"Reproduce: `controlvla study --config {study.name} --report` recounts it from the trials"
  if only:
    line += f"; `controlvla study --config {study.name} --only '{only}'` runs its cells"
  return line + "."


def _section(title: str, body: str, study, only: str = "", note: str = "") -> list[str]:
  return ["", f"### {title}", "", *([note, ""] if note else []), body, "", _reproduce(study, only)]


def markdown(study, rows: list[dict], prefix: str = "") -> str:
  index = Index(study, rows)
  planned = plan(study, rows)
  done = sum(cell_done(study, p, index) for p in planned)
  md = [
    f"Study `{study.name}` (configs/{study.name}.py holds the protocol). Trials: "
    f"`{prefix}trials.jsonl`, one line per rollout.",
    "",
  ]
  if not rows:
    md += ["**Not run yet**: the trials file has no line. Every table below fills as cells finish."]
  else:
    md += [f"**{done} of {len(planned)} planned cells are done** (the plan grows as the "
           "validation stages decide it); every table pools what is there, so read it as a state."]  # fmt: skip
  md += _section("Prior check", tables.prior_table(index), study, "prior*",
                 "Each prior's own policy against single-task scratch at its selected step, "
                 "validation layouts (prior vs scratch, successes of trials).")  # fmt: skip
  md += _section("Settings and headroom", tables.settings_table(index), study, "selection/*")
  md += _section("Learning rate and normalizer (selection stage, seed 0, validation)",
                 tables.selection_table(index, rows), study, "selection/*",
                 "Success at each grid point's selected step (of validation layouts) and that "
                 "step; the chosen point by the protocol's rule.")  # fmt: skip
  for q in study.questions:
    md += _section(f"Question: {q.text}", tables.question_table(index, rows, q), study, "main/*",
                   f"`{q.name}`: one Holm family over every row below; per seed: arm - against "
                   "successes.")  # fmt: skip
  dose = tables.dose(index, rows)
  md += _section("Dose response (main setting, in-domain)",
                 _dose_lines(dose) + (f"\n\n![dose response]({prefix}{plots.DOSE})" if dose else ""),
                 study, "main/*")  # fmt: skip
  md += _section("Validation curves and selected steps", tables.curves_table(index, rows), study,
                 "selection/*", "Successes per kept checkpoint; bold: the selected step; plateau: "
                 f"the last {study.plateau_last} within {study.plateau_points:.0%} of the best.")  # fmt: skip
  main = decisions.settings(index).main
  if main and any(tables.curves(index, rows)):
    md += ["", f"![validation curves]({prefix}{plots.CURVES})"]
  md += _section("Retention under the graded conditions (main setting)",
                 tables.retention_table(index, rows), study, "main/*",
                 "Test successes per condition, (retention = condition / in-domain).")  # fmt: skip
  for setting, _ in decisions.settings(index).active:
    for camera in study.cameras if setting == main else study.cameras[:1]:
      md += _section(f"{setting.task}, {setting.demos} demos, {camera}: ControlVLA against each arm",
                     tables.tests_table(index, rows, setting, camera), study,
                     f"main/{setting.task}/{setting.demos}/{camera}/*",
                     "CMH stratified by seed, Holm over the arms (the old study's tests).")  # fmt: skip
  return "\n".join(md).rstrip() + "\n"


def _dose_lines(dose: dict) -> str:
  if not dose:
    return "(not run yet)"
  lines = ["| arms | prior | episodes | test success |", "| --- | --- | --- | --- |"]
  for line, points in dose.items():
    for (name, episodes), (k, n) in points.items():
      lines.append(f"| {line} | {name} | {episodes} | {tables.rate_cell(k, n)} |")
  return "\n".join(lines)


def write(study) -> pathlib.Path:
  """Writes <results>/RESULTS.md and the study's section of `results_md` (if it names one)."""
  rows = read_trials(study)
  study.results.mkdir(parents=True, exist_ok=True)
  path = study.results / "RESULTS.md"
  path.write_text(f"# Meta-World decisive study `{study.name}`\n\n" + markdown(study, rows))
  if study.results_md:
    prefix = str(study.results.relative_to(pathlib.Path(study.results_md).parent)) + "/"
    study_report.replace_section(
      pathlib.Path(study.results_md), study.name, markdown(study, rows, prefix)
    )
  return path


def write_all(study) -> pathlib.Path:
  """The figures, then the Markdown (what `controlvla study --report` runs)."""
  plots.write(study, read_trials(study))
  return write(study)
