"""The decisive study's cells, in the order the shards take them, as far as its trial lines have
decided them (studies/decisive/decisions.py).

A cell is one unit a shard runs whole, so a stopped study loses at most one:
  prior        pre-train one prior (kept with the results) and evaluate it on its check tasks;
  prior_check  a single-task scratch run on a check task's corpus episodes, its validation curve;
  selection    one grid point (lr, norm) of one arm on seed `selection_seed`: its validation curve;
  main         one arm at its chosen point and one seed: training (seed `selection_seed` is the
               selection's run), the validation curve, the selected step, and the test trials
               at that step (in-domain, and under the graded conditions on the main setting).
What is not decided yet is planned on assumptions (an undecided prior usable, an undecided
setting with headroom, an unchosen point as lr and norm None) and marked not ready: `--status`
counts it, no shard takes it. A decided cell is `ready` once its data are collected too (its
few-shot or check set, a prior's corpus: studies/decisive/corpora.py `has_data`), so the shards
take cells as shard 0 collects their sets.
"""

from __future__ import annotations

import fnmatch
from typing import NamedTuple

from controlvla_jax.studies.decisive import corpora, decisions, selection
from controlvla_jax.studies.decisive.decisions import Index, Run
from controlvla_jax.studies.decisive.schema import DecisiveConfig
from controlvla_jax.studies.study_config import slug
from controlvla_jax.studies.variants import VARIANTS


class Cell(NamedTuple):
  stage: str  # "prior", "prior_check", "selection" or "main"
  run: Run | None  # None for a prior cell
  prior: str | None = None  # a prior cell's prior


class Planned(NamedTuple):
  cell: Cell
  ready: bool  # everything it depends on is decided and there (`ready` adds its data)
  conditions: tuple = (None,)  # a main cell's test conditions


def ready(study: DecisiveConfig, planned: Planned) -> bool:
  """Whether a shard may take the cell: decided (`Planned.ready`) and its data collected."""
  return planned.ready and corpora.has_data(study, planned.cell)


def cell_name(cell: Cell) -> str:
  """How `--only` and the claims spell a cell."""
  if cell.stage == "prior":
    return f"prior/{cell.prior}"
  r = cell.run
  lr = "?" if r.lr is None else f"{r.lr:g}"
  parts = (r.task, r.demos, r.camera, r.variant, r.prior or "scratch", f"lr{lr}", r.norm or "?")
  return "/".join([cell.stage, *map(str, parts), "jitter" if r.jitter else "plain", f"s{r.seed}"])


def selected(planned: Planned, only: tuple[str, ...]) -> bool:
  """Whether a cell's name matches one of the glob patterns `only` (all cells without any)."""
  return not only or any(fnmatch.fnmatchcase(cell_name(planned.cell), p) for p in only)


def run_name(run: Run) -> str:
  """A run's folder under runs/: a main cell of seed `selection_seed` shares its selection's."""
  lr = f"{run.lr:g}".replace(".", "p")
  bits = (slug(run.task), run.demos, run.camera, run.variant, run.prior or "scratch", f"lr{lr}")
  return "_".join(map(str, (*bits, run.norm, "jit" if run.jitter else "plain", f"s{run.seed}")))


def curve_stage(study: DecisiveConfig, cell: Cell) -> str:
  """The stage of a cell's validation lines: a main cell's run that is a selection run (seed
  `selection_seed`, no jitter) has its curve from the selection already."""
  if cell.stage != "main":
    return cell.stage
  r = cell.run
  return "selection" if r.seed == study.selection_seed and not r.jitter else "validation"


def plan(study: DecisiveConfig, rows: list[dict]) -> list[Planned]:
  """Every cell of the study as its trial lines decide it, in run order (the module doc)."""
  index = Index(study, rows)
  out = [Planned(Cell("prior", None, p.name), True) for p in study.priors]
  own = [decisions.own_run(study, p, t) for p in study.priors for t in study.prior_check_tasks]
  out += [Planned(Cell("prior_check", r), True) for r in dict.fromkeys(own)]
  chosen = decisions.settings(index)
  scratch = [v for v in study.variants if not VARIANTS[v].pretrained]
  first = study.cameras[0]
  headroom = [(Run(s.task, s.demos, first, v, None, None, None, False, 0), True)
              for s in chosen.candidates for v in scratch]  # fmt: skip
  arms = []
  for s, decided in chosen.active:
    main = s == chosen.main
    ok = decided and (not main or chosen.main_decided)
    for camera in study.cameras if main else (first,):
      arms += _arm_groups(study, index, s, camera, main, ok)
  out += [p for g, ok in headroom + [a[:2] for a in arms] for p in _selection(study, g, ok)]
  for g, ok, main in arms:
    out += _main(study, index, g, ok, main)
  first_of = {}
  for p in out:  # a cell planned twice keeps its first place (and readiness)
    first_of.setdefault(p.cell, p)
  return list(first_of.values())


def _arm_groups(study, index, setting, camera, main: bool, ok: bool) -> list:
  """(group, decided, on the main setting) of the arms on one setting and camera: the scratch
  arms, the pre-trained ones from the largest usable prior, and on the main setting's first
  camera the dose arms from every other prior not found unusable."""
  first = camera == study.cameras[0]
  largest, known = decisions.largest(index, camera)
  out = []
  for v in study.variants:
    base = Run(setting.task, setting.demos, camera, v, None, None, None, False, 0)
    if not VARIANTS[v].pretrained:
      out.append((base, ok, main))
      continue
    if largest is not None:
      out.append((base._replace(prior=largest.name), ok and known, main))
    if main and first and v in study.dose_variants:
      for p in (p for p in study.priors if p.camera == camera and p != largest):
        use = decisions.usable(index, p)
        if use is not False:
          out.append((base._replace(prior=p.name), ok and use is True, main))
  return out


def _selection(study, group: Run, ok: bool) -> list[Planned]:
  return [
    Planned(Cell("selection", group._replace(lr=lr, norm=n, seed=study.selection_seed)), ok)
    for lr, n in decisions.grid(study, group.variant)
  ]


def _main(study, index: Index, group: Run, ok: bool, main: bool) -> list[Planned]:
  """The main cells of one arm (and its jitter twin where it is a generalization arm: the main
  setting's first camera, not a dose arm), at the chosen point once there is one."""
  point = decisions.chosen(index, group) if ok else None
  lr, norm = point or (None, None)
  largest = decisions.largest(index, group.camera)[0]
  general = main and group.camera == study.cameras[0]
  general = general and (group.prior is None or (largest and group.prior == largest.name))
  conditions = (None, *study.conditions) if general else (None,)
  twins = (False, True) if general else (False,)
  return [
    Planned(
      Cell("main", group._replace(lr=lr, norm=norm, jitter=j, seed=s)),
      point is not None,
      conditions,
    )  # fmt: skip
    for j in twins
    for s in study.seeds
  ]


def evaluations(study: DecisiveConfig, planned: Planned, index: Index) -> tuple[int, int]:
  """(evaluations done, evaluations the cell holds): a prior's check tasks; a run's kept steps,
  and a main cell's test conditions."""
  cell = planned.cell
  if cell.stage == "prior":
    prior = next(p for p in study.priors if p.name == cell.prior)
    got = [index.get("prior_check", decisions.prior_run(prior, t)) for t in study.prior_check_tasks]
    done = sum(bool(g) and g[max(g)][1] >= study.prior_check_trials for g in got)
    return done, len(got)
  need = study.prior_check_trials if cell.stage == "prior_check" else study.validation_trials
  got = index.get(curve_stage(study, cell), cell.run)
  steps = decisions.kept_steps(study)
  done = sum(got.get(s, (0, 0))[1] >= need for s in steps)
  if cell.stage != "main":
    return done, len(steps)
  tests = len(planned.conditions)
  if done < len(steps):
    return done, len(steps) + tests
  step = selection.selected_step(got)
  done += sum(
    index.get("main", cell.run, c).get(step, (0, 0))[1] >= study.trials for c in planned.conditions
  )
  return done, len(steps) + tests


def cell_done(study: DecisiveConfig, planned: Planned, index: Index) -> bool:
  done, total = evaluations(study, planned, index)
  return done == total
