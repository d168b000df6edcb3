"""The decisive study's schema: `DecisiveConfig` extends the study's (`StudyConfig`: folders,
camera, image size, batch, rollout caps, workers, the base experiments) with what this protocol
adds: several priors and their check, settings with a headroom rule and spares, the lr and
normalizer grid of the selection stage, long constant-lr runs with kept checkpoints, the graded
test conditions, the colour-jitter arms, the second camera, and the questions with their Holm
families. configs/sim_decisive.py is one; `check` refuses its mistakes before anything runs."""

from __future__ import annotations

import dataclasses
import math

from controlvla_jax.errors import UserError
from controlvla_jax.studies.study_config import StudyConfig
from controlvla_jax.studies.variants import VARIANTS


@dataclasses.dataclass(frozen=True)
class Prior:
  """One pre-training: a corpus (tasks x episodes, randomized appearance), a seed, a camera."""

  name: str  # how trial lines (`prior_name`), folders and arm labels call it, e.g. "p2250s0"
  tasks: tuple[str, ...]  # the corpus' tasks
  episodes: int  # demos per task (layout seeds collect_seed ..)
  seed: int = 0  # pre-training seed
  camera: str = "gripperPOV"  # the frames it trains on

  @property
  def size(self) -> int:
    """The corpus' episodes (`prior_episodes` in the trial lines)."""
    return len(self.tasks) * self.episodes


@dataclasses.dataclass(frozen=True)
class Setting:
  task: str  # a held-out task (outside every corpus)
  demos: int  # few-shot demos (canonical appearance, layout seeds collect_seed ..)


@dataclasses.dataclass(frozen=True)
class Question:
  """One question and its Holm family: every pair on every setting in `scope`, under each of
  `conditions`. An arm is `variant[@prior][+jitter][#camera]` (`parse_arm`); without `@prior`
  a pre-trained arm starts from the largest usable prior."""

  name: str
  text: str  # the question as the report asks it
  pairs: tuple[tuple[str, str], ...]  # (arm, the arm it is tested against)
  scope: str = "settings"  # "settings": every active setting; "main": the main setting only
  conditions: tuple[str | None, ...] = (None,)  # None: in-domain, else a graded condition


@dataclasses.dataclass(frozen=True)
class DecisiveConfig(StudyConfig):
  priors: tuple[Prior, ...] = ()  # every pre-training, the largest first (run order)
  prior_check_tasks: tuple[str, ...] = ()  # own training tasks each prior is checked on
  prior_check_trials: int = 20  # validation layouts per task
  prior_check_wins: int = 3  # tasks a prior must win against single-task scratch to be used
  prior_check_lr: float = 1e-3  # the single-task scratch runs' lr
  base_pretrain_steps: int = 15_000  # pre-training steps of a `base_corpus`-episode corpus
  base_corpus: int = 240  # (`pretrain_steps_for`: steps grow with the square root of the size)
  settings: tuple[Setting, ...] = ()  # (task, demos), the main one first
  spare_settings: tuple[Setting, ...] = ()  # replacements, in order, for settings without headroom
  active_settings: int = 3  # settings with headroom the study runs
  headroom: float = 0.70  # a setting whose headroom arms reach this on validation has none
  headroom_arms: tuple[str, ...] = ("dp_scratch",)
  dose_variants: tuple[str, ...] = ("controlvla", "no_object_branch")  # from every usable prior
  lr_grid: tuple[float, ...] = (3e-4, 1e-3)  # peak lr of every parameter, chosen per arm
  norm_grid: tuple[str, ...] = ("prior", "task")  # pre-trained arms' action normalizer
  selection_seed: int = 0  # the selection stage's training seed (a main-stage seed too)
  run_steps: int = 8000  # every fine-tuning run's length (constant lr after the warm-up)
  warmup_steps: int = 500
  keep_every: int = 1000  # K: a checkpoint kept and evaluated on validation every K steps
  validation_trials: int = 20  # validation layouts per kept checkpoint
  plateau_last: int = 3  # the plateau check: the last checkpoints ...
  plateau_points: float = 0.15  # ... each within this of the run's best validation success
  conditions: tuple[str, ...] = ()  # graded test conditions (sim/appearance.py) on the main setting
  jitter: tuple[float, float, float, float] = (
    0.3,
    0.4,
    0.5,
    0.08,
  )  # the jitter arms' colour jitter
  crop_scale: float = 1.0  # data.crop_scale of every run (1.0: jitter moves no pixel)
  cameras: tuple[str, ...] = ("gripperPOV",)  # the first is every setting's; the rest: main only
  questions: tuple[Question, ...] = ()


def pretrain_steps_for(study: DecisiveConfig, prior: Prior) -> int:
  """base_pretrain_steps x sqrt(size / base_corpus), to the nearest 1,000 steps (to the nearest
  step below 1,000: the tests' tiny studies)."""
  steps = study.base_pretrain_steps * math.sqrt(prior.size / study.base_corpus)
  return round(steps / 1000) * 1000 if steps >= 1000 else max(1, round(steps))


def check(study: DecisiveConfig) -> None:
  """The config's mistakes, before anything runs."""
  from controlvla_jax.sim import appearance  # imports MuJoCo: only where the study runs

  if unknown := sorted(set(study.variants) - set(VARIANTS)):
    raise UserError(f"unknown variants {unknown}", f"choose from {', '.join(VARIANTS)}")
  if bad := sorted(set(study.conditions) - set(appearance.CONDITIONS)):
    raise UserError(f"unknown conditions {bad}", f"choose from {', '.join(appearance.CONDITIONS)}")
  names = [p.name for p in study.priors]
  if len(set(names)) != len(names):
    raise UserError(f"prior names {names} repeat", "give every prior its own name")
  if study.run_steps % study.keep_every:
    raise UserError(
      f"run_steps {study.run_steps} is not a multiple of keep_every {study.keep_every}",
      "the last step must be a kept checkpoint",
    )
  if not study.lr_grid or not set(study.norm_grid) <= {"prior", "task"} or not study.norm_grid:
    raise UserError("lr_grid and norm_grid must be non-empty; norms are prior or task")
  if study.camera != study.cameras[0]:
    raise UserError(f"camera {study.camera} is not cameras[0] {study.cameras[0]}")
  for q in study.questions:
    for arm in (a for pair in q.pairs for a in pair):
      parse_arm(study, arm)
    if bad := sorted(set(q.conditions) - {None, *study.conditions}, key=str):
      raise UserError(f"question {q.name}: conditions {bad} are not the study's")


def parse_arm(study: DecisiveConfig, arm: str) -> tuple[str, str | None, bool, str]:
  """`variant[@prior][+jitter][#camera]` -> (variant, prior name or None, jitter, camera)."""
  rest, _, camera = arm.partition("#")
  rest, plus, jitter = rest.partition("+")
  variant, _, prior = rest.partition("@")
  names = {p.name for p in study.priors}
  if (
    variant not in study.variants or (prior and prior not in names) or jitter not in ("", "jitter")
  ):
    raise UserError(f"arm {arm!r}", "variant[@prior][+jitter][#camera] of the study's names")
  if camera and camera not in study.cameras:
    raise UserError(f"arm {arm!r}: camera {camera} is not one of {study.cameras}")
  return variant, prior or None, bool(plus), camera or study.cameras[0]
