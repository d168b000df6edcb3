"""What the decisive study has decided so far, from its trial lines alone: the validation curve of
every run (`Index`), each prior's check, the largest usable prior per camera, the (lr, norm) each
arm runs at, the settings with headroom and the main one. A decision whose trials are not all
there yet is undecided (None); the rules themselves are studies/decisive/selection.py's."""

from __future__ import annotations

import collections
from typing import NamedTuple

from controlvla_jax.studies.decisive import selection
from controlvla_jax.studies.decisive.schema import DecisiveConfig, Prior, Setting
from controlvla_jax.studies.variants import VARIANTS

CURVE_STAGES = ("prior_check", "selection", "validation")  # stages on validation layouts


class Run(NamedTuple):
  """One fine-tuning run (or, with variant "prior", a prior evaluated as it is)."""

  task: str
  demos: int  # few-shot demos (the prior check: the corpus' episodes per task)
  camera: str
  variant: str
  prior: str | None  # the prior's name; None from scratch
  lr: float | None  # None: not chosen yet
  norm: str | None  # "prior" or "task"; None: not chosen yet
  jitter: bool
  seed: int


def run_of(row: dict) -> Run:
  return Run(*(row[k] for k in ("task", "demos", "camera", "variant")), row["prior_name"],
             row["lr"], row["norm"], row["jitter"], row["seed"])  # fmt: skip


class Index:
  """The trial lines by (stage, run, perturbation) -> {checkpoint step: (successes, trials)}."""

  def __init__(self, study: DecisiveConfig, rows: list[dict]):
    self.study = study
    acc = collections.defaultdict(lambda: collections.defaultdict(lambda: [0, 0]))
    for r in rows:
      kn = acc[(r["stage"], run_of(r), r["perturbation"])][r["checkpoint_step"]]
      kn[0] += bool(r["success"])
      kn[1] += 1
    self.counts = {k: {s: tuple(kn) for s, kn in v.items()} for k, v in acc.items()}

  def get(self, stage: str, run: Run, perturbation=None) -> dict:
    return self.counts.get((stage, run, perturbation), {})

  def curve(self, stage: str, run: Run, trials: int | None = None) -> dict | None:
    """The run's validation curve under `stage` if every kept step has `trials` trials."""
    got = self.get(stage, run)
    steps = kept_steps(self.study)
    need = trials or self.study.validation_trials
    return got if all(got.get(s, (0, 0))[1] >= need for s in steps) else None


def kept_steps(study: DecisiveConfig) -> list[int]:
  return list(range(study.keep_every, study.run_steps + 1, study.keep_every))


def grid(study: DecisiveConfig, variant: str) -> list[tuple[float, str]]:
  """The (lr, norm) points an arm's selection runs: norms only for pre-trained arms."""
  norms = study.norm_grid if VARIANTS[variant].pretrained else ("task",)
  return [(lr, n) for lr in study.lr_grid for n in norms]


def own_run(study: DecisiveConfig, prior: Prior, task: str) -> Run:
  """The prior check's single-task scratch run on `task`'s episodes of the prior's corpus."""
  lr = study.prior_check_lr
  return Run(task, prior.episodes, prior.camera, "dp_scratch", None, lr, "task", False, 0)


def prior_run(prior: Prior, task: str) -> Run:
  """A prior evaluated as it is on its own task (seed 0's layouts: those of `own_run`)."""
  return Run(task, prior.episodes, prior.camera, "prior", prior.name, None, None, False, 0)


def prior_check(index: Index, prior: Prior) -> list[str] | None:
  """The check tasks the prior wins against single-task scratch, None until all are measured."""
  study = index.study
  mine, scratch = {}, {}
  for task in study.prior_check_tasks:
    got = index.get("prior_check", prior_run(prior, task))
    kn = got[max(got)] if got else (0, 0)  # the prior's final step
    curve = index.curve("prior_check", own_run(study, prior, task), study.prior_check_trials)
    if kn[1] < study.prior_check_trials or curve is None:
      return None
    mine[task], scratch[task] = kn, curve
  return selection.prior_wins(mine, scratch)


def usable(index: Index, prior: Prior) -> bool | None:
  wins = prior_check(index, prior)
  return None if wins is None else len(wins) >= index.study.prior_check_wins


def largest(index: Index, camera: str) -> tuple[Prior | None, bool]:
  """(the largest usable prior of `camera`, whether that is decided): an undecided larger prior
  is assumed usable, so the answer is decided only when every larger one is."""
  for p in sorted((p for p in index.study.priors if p.camera == camera), key=lambda p: -p.size):
    ok = usable(index, p)
    if ok is None:
      return p, False
    if ok:
      return p, True
  return None, True


def chosen(index: Index, group: Run) -> tuple[float, str] | None:
  """The (lr, norm) of an arm (`group`: its run without lr, norm and seed), None until every
  grid point's selection run has its curve."""
  study = index.study
  curves = {}
  for lr, norm in grid(study, group.variant):
    run = group._replace(lr=lr, norm=norm, seed=study.selection_seed)
    if (curve := index.curve("selection", run)) is None:
      return None
    curves[(lr, norm)] = curve
  return selection.choose(curves)


def headroom(index: Index, setting: Setting) -> bool | None:
  """Whether `setting` has headroom (selection.has_headroom over the headroom arms at their
  chosen points), None until their selection runs are all there."""
  study, rates = index.study, []
  for v in study.headroom_arms:
    group = Run(setting.task, setting.demos, study.cameras[0], v, None, None, None, False, 0)
    if (point := chosen(index, group)) is None:
      return None
    run = group._replace(lr=point[0], norm=point[1], seed=study.selection_seed)
    k, n = selection.at_selected(index.curve("selection", run))
    rates.append(k / n)
  return selection.has_headroom(rates, study.headroom)


class Settings(NamedTuple):
  candidates: list  # settings whose from-scratch selection runs (the headroom test) run
  active: list  # [(setting, decided)]: with headroom, or assumed to have it while undecided
  main: Setting | None  # the first active one (assumed while undecided)
  main_decided: bool


def settings(index: Index) -> Settings:
  """The settings in order, then the spares, until `active_settings` of them have headroom or
  are undecided (each undecided one may yet have it)."""
  study = index.study
  candidates, active = [], []
  for s in (*study.settings, *study.spare_settings):
    if len(active) >= study.active_settings:
      break
    candidates.append(s)
    h = headroom(index, s)
    if h is not False:
      active.append((s, h is True))
  main = active[0] if active else (None, True)
  return Settings(candidates, active, main[0], main[1])
