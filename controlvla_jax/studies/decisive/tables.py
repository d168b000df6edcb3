"""The decisive study's tables, from its trial lines alone: the prior check, the settings'
headroom, the (lr, norm) selection, every run's validation curve with its selected step and
plateau check, per setting and camera the old study's tests, one Holm family per question
(with the discordant pairs and where seeds differ in sign), the dose response and the
retention under the graded conditions."""

from __future__ import annotations

from controlvla_jax.studies import significance
from controlvla_jax.studies.decisive import decisions, selection
from controlvla_jax.studies.decisive.decisions import Index, Run
from controlvla_jax.studies.decisive.schema import parse_arm
from controlvla_jax.studies.tables import rate_cell
from controlvla_jax.studies.variants import VARIANTS


def _pct(k: int, n: int) -> str:
  return f"{k}/{n}" if n else "-"


def prior_table(index: Index) -> str:
  study = index.study
  head = "| prior | episodes | " + " | ".join(study.prior_check_tasks) + " | wins | used |"
  lines = [head, "|" + " --- |" * (len(study.prior_check_tasks) + 4)]
  for p in study.priors:
    cells = []
    for t in study.prior_check_tasks:
      got = index.get("prior_check", decisions.prior_run(p, t))
      curve = index.curve("prior_check", decisions.own_run(study, p, t), study.prior_check_trials)
      mine = _pct(*got[max(got)]) if got else "-"
      scratch = _pct(*selection.at_selected(curve)) if curve else "-"
      cells.append(f"{mine} vs {scratch}")
    wins = decisions.prior_check(index, p)
    used = "-" if wins is None else "yes" if len(wins) >= study.prior_check_wins else "**no**"
    won = "-" if wins is None else str(len(wins))
    lines.append(
      f"| {p.name} ({p.camera}) | {p.size} | " + " | ".join(cells) + f" | {won} | {used} |"
    )
  return "\n".join(lines)


def _group(setting, camera: str, variant: str, prior=None, jitter=False) -> Run:
  return Run(setting.task, setting.demos, camera, variant, prior, None, None, jitter, 0)


def settings_table(index: Index) -> str:
  study = index.study
  s = decisions.settings(index)
  arms = study.headroom_arms
  lines = ["| setting | " + " | ".join(arms) + " (chosen lr, at its selected step) | headroom |",
           "|" + " --- |" * (len(arms) + 2)]  # fmt: skip
  for setting in s.candidates:
    cells = []
    for v in arms:
      g = _group(setting, study.cameras[0], v)
      point = decisions.chosen(index, g)
      run = point and g._replace(lr=point[0], norm=point[1], seed=study.selection_seed)
      kn = selection.at_selected(index.curve("selection", run)) if run else (0, 0)
      cells.append(f"{rate_cell(*kn)} (lr {point[0]:g})" if point else "-")
    h = decisions.headroom(index, setting)
    h_text = (
      "-" if h is None else "yes" + (" (main)" if setting == s.main else "") if h else "**no**"
    )
    lines.append(
      f"| {setting.task}, {setting.demos} demos | " + " | ".join(cells) + f" | {h_text} |"
    )
  return "\n".join(lines)


def groups(index: Index, rows: list[dict]) -> list[Run]:
  """Every arm (a run without lr, norm and seed) with selection or main lines, in line order."""
  seen = {}
  for r in rows:
    if r["stage"] in ("selection", "validation", "main"):
      run = decisions.run_of(r)
      seen.setdefault(run._replace(lr=None, norm=None, seed=0), None)
  return list(seen)


def selection_table(index: Index, rows: list[dict]) -> str:
  study = index.study
  lines = ["| arm | " + " | ".join(f"lr {lr:g}, {n}" for lr in study.lr_grid for n in study.norm_grid)
           + " | chosen |", "|" + " --- |" * (len(study.lr_grid) * len(study.norm_grid) + 2)]  # fmt: skip
  for g in groups(index, rows):
    if g.jitter:
      continue
    cells = []
    for lr in study.lr_grid:
      for n in study.norm_grid:
        run = g._replace(lr=lr, norm=n, seed=study.selection_seed)
        curve = index.curve("selection", run)
        cells.append(
          f"{_pct(*selection.at_selected(curve))} at {selection.selected_step(curve)}"
          if curve
          else "-"
        )
    point = decisions.chosen(index, g)
    lines.append(f"| {arm_name(g)} | " + " | ".join(cells) + f" | {_point(point)} |")
  return "\n".join(lines)


def _point(point) -> str:
  return "-" if point is None else f"lr {point[0]:g}, norm {point[1]}"


def arm_name(g: Run) -> str:
  return (
    f"{g.task} {g.demos} {g.camera} {g.variant}"
    + (f"@{g.prior}" if g.prior else "")
    + ("+jitter" if g.jitter else "")
  )


def curves(index: Index, rows: list[dict]) -> list[tuple[Run, dict, int, bool]]:
  """(run, validation curve, selected step, plateaued) of every run whose curve is complete."""
  study = index.study
  out = []
  for key in sorted(
    {(r["stage"], decisions.run_of(r)) for r in rows if r["stage"] in ("selection", "validation")},
    key=str,
  ):
    curve = index.curve(key[0], key[1])
    if curve:
      ok = selection.plateaued(curve, study.plateau_last, study.plateau_points)
      out.append((key[1], curve, selection.selected_step(curve), ok))
  return out


def curves_table(index: Index, rows: list[dict]) -> str:
  steps = decisions.kept_steps(index.study)
  lines = ["| run | " + " | ".join(map(str, steps)) + " | selected | plateau |",
           "|" + " --- |" * (len(steps) + 3)]  # fmt: skip
  for run, curve, step, ok in curves(index, rows):
    cells = [("**" + _pct(*curve[s]) + "**") if s == step else _pct(*curve[s]) for s in steps]
    name = f"{arm_name(run)} lr {run.lr:g} {run.norm} s{run.seed}"
    lines.append(f"| {name} | " + " | ".join(cells) + f" | {step} | {'yes' if ok else '**no**'} |")
  return "\n".join(lines)


def arm_rows(index: Index, rows: list[dict], setting, arm: str, condition=None) -> list[dict]:
  """The test lines of an arm (`variant[@prior][+jitter][#camera]`) on a setting under a
  condition, relabelled with the arm's name (for significance.compare)."""
  variant, prior, jitter, camera = parse_arm(index.study, arm)
  if VARIANTS[variant].pretrained and prior is None:
    largest = decisions.largest(index, camera)[0]
    prior = largest.name if largest else "-"
  prior = prior if VARIANTS[variant].pretrained else None
  return [
    {**r, "variant": arm}
    for r in rows
    if r["stage"] == "main" and r["task"] == setting.task and r["demos"] == setting.demos
    and r["camera"] == camera and r["variant"] == variant and r["prior_name"] == prior
    and r["jitter"] == jitter and r["perturbation"] == condition
  ]  # fmt: skip


def question_table(index: Index, rows: list[dict], question) -> str:
  """One question's Holm family: every pair on every setting of its scope under each condition
  that has lines of both arms."""
  s = decisions.settings(index)
  scope = [a for a, _ in s.active] if question.scope == "settings" else [s.main] if s.main else []
  found = []
  for setting in scope:
    for c in question.conditions:
      for a, b in question.pairs:
        ra, rb = arm_rows(index, rows, setting, a, c), arm_rows(index, rows, setting, b, c)
        if ra and rb:
          cmp = significance.compare(ra + rb, setting.task, a, c)[0]
          found.append((setting, c, cmp, significance.discordant(ra, rb)))
  if not found:
    return "(not run yet: no pair of this question has test trials of both arms)"
  adjusted = significance.holm({str(i): f[2].p_value for i, f in enumerate(found)})
  lines = ["| setting | condition | arm | against | arm k/n | against k/n | difference [95% CI] "
           "| discordant (arm only / against only) | per seed | CMH p | Holm p |",
           "|" + " --- |" * 11]  # fmt: skip
  for i, (setting, c, r, d) in enumerate(found):
    per_seed = [c_.ref_successes - c_.successes for c_ in r.per_seed]  # arm - against
    diffs = ", ".join(f"{x:+d}" for x in per_seed)
    split = " (**seeds differ in sign**)" if min(per_seed) < 0 < max(per_seed) else ""
    lines.append(
      f"| {setting.task} {setting.demos} | {c or 'in-domain'} | {r.reference} | {r.variant} "
      f"| {r.ref_successes}/{r.trials} | {r.successes}/{r.trials} "
      f"| {100 * r.difference:+.1f} pp [{100 * r.diff_low:+.1f}, {100 * r.diff_high:+.1f}] "
      f"| {d.a_only} / {d.b_only} | {diffs}{split} | {significance.p_text(r.p_value)} "
      f"| {significance.p_text(adjusted[str(i)])} |"
    )
  return "\n".join(lines)


def tests_table(index: Index, rows: list[dict], setting, camera: str) -> str:
  """The old study's tests: ControlVLA against every other arm, Holm over the arms."""
  arms = [
    v + ("" if camera == index.study.cameras[0] else f"#{camera}") for v in index.study.variants
  ]
  mine = [r for a in arms for r in arm_rows(index, rows, setting, a)]
  if len({r["variant"] for r in mine}) < 2 or arms[0] not in {r["variant"] for r in mine}:
    return "(not run yet: ControlVLA and at least one other arm are needed for a test.)"
  return significance.comparison_table(significance.compare(mine, setting.task, arms[0]))


def dose(index: Index, rows: list[dict]) -> dict:
  """{(variant, branch): {prior episodes: (k, n)}} of the main setting's in-domain test lines on
  the first camera, no jitter: the dose arms from each prior, the scratch arms at 0."""
  main = decisions.settings(index).main
  out: dict = {}
  for r in rows:
    ok = main and r["stage"] == "main" and r["task"] == main.task and r["demos"] == main.demos
    ok = (
      ok and r["camera"] == index.study.cameras[0] and not r["jitter"] and r["perturbation"] is None
    )
    if not ok:
      continue
    branch = VARIANTS[r["variant"]].branch
    key = (r["prior_name"] or "scratch", r["prior_episodes"])
    kn = out.setdefault("with object branch" if branch else "without", {}).setdefault(key, [0, 0])
    kn[0] += bool(r["success"])
    kn[1] += 1
  return {
    line: {k: tuple(v) for k, v in sorted(d.items(), key=lambda kv: kv[0][1])}
    for line, d in out.items()
  }


def retention_table(index: Index, rows: list[dict]) -> str:
  """Per generalization arm (main setting, first camera, with and without jitter): in-domain
  success, and per condition its success and retention (condition / in-domain)."""
  study, main = index.study, decisions.settings(index).main
  if main is None:
    return "(not run yet)"
  conds = study.conditions
  lines = ["| arm | in-domain | " + " | ".join(conds) + " |", "|" + " --- |" * (len(conds) + 2)]
  for v in study.variants:
    for jitter in (False, True):
      arm = v + ("+jitter" if jitter else "")
      base = arm_rows(index, rows, main, arm)
      if not base:
        continue
      k0, n0 = sum(r["success"] for r in base), len(base)
      cells = []
      for c in conds:
        mine = arm_rows(index, rows, main, arm, c)
        k, n = sum(r["success"] for r in mine), len(mine)
        ret = f" ({(k / n) / (k0 / n0):.2f})" if n and k0 else ""
        cells.append(f"{_pct(k, n)}{ret}" if n else "-")
      lines.append(f"| {arm} | {rate_cell(k0, n0)} | " + " | ".join(cells) + " |")
  return "\n".join(lines)
