"""The study's schema (`StudyConfig`, one frozen dataclass: configs/sim_study.py is one) and the
rules that follow from it alone: its mistakes (`check`), a variant's budget, the few-shot sets
and the names that folders and datasets take."""

from __future__ import annotations

import dataclasses
import pathlib

from controlvla_jax.errors import UserError
from controlvla_jax.studies.variants import DEFAULT_VARIANTS, VARIANTS


@dataclasses.dataclass(frozen=True)
class StudyConfig:
  out_dir: str = "runs/study"  # datasets and runs (large, not committed)
  results_dir: str = ""  # trials.jsonl, RESULTS.md, plots, videos ("" = out_dir)
  results_md: str = ""  # a markdown file whose <!-- study:NAME --> section gets the report
  pretrain_config: str = "sim"  # experiment of the pre-training run
  finetune_config: str = "sim_finetune"  # experiment every fine-tuning run starts from
  pretrain_tasks: tuple[str, ...] = ()  # the pre-training corpus' tasks
  pretrain_episodes: int = 20  # demos per pre-training task
  eval_tasks: tuple[str, ...] = ()  # held-out tasks; the first one is the main task
  demos: tuple[int, ...] = (10, 20)  # few-shot set sizes (nested: the 10 are the first of the 20)
  variants: tuple[str, ...] = DEFAULT_VARIANTS  # the arms on the main task
  secondary_variants: tuple[str, ...] = ()  # the arms on the other tasks (() = `variants`)
  seeds: tuple[int, ...] = (0, 1)  # training seeds per cell
  trials: int = 50  # evaluation rollouts per cell, on held-out test layouts
  perturbations: tuple[str, ...] = ()  # appearance changes (sim/perturb.py) on the main task
  scaling_task: str = ""  # the data-scaling curve's task ("" = none)
  scaling_demos: tuple[int, ...] = (10, 20, 50)
  scaling_variants: tuple[str, ...] = ("controlvla", "dp_scratch")
  pilot_tasks: tuple[str, ...] = ()  # candidate tasks of the pilot ("" = no pilot)
  pilot_steps: tuple[int, ...] = ()  # the pilot's evaluated budgets (its run is the longest)
  pilot_demos: int = 10
  pilot_seeds: tuple[int, ...] = (0,)
  pilot_trials: int = 20  # per budget, on validation layouts
  prior_tasks: tuple[str, ...] = ()  # pre-training tasks the pre-trained policy is tried on
  prior_trials: int = 10
  scratch_lr: float = 0.0  # peak lr (every parameter) of from-scratch arms; 0: the config's
  finetune_lr: float = 0.0  # peak lr (every parameter) of pre-trained arms; 0: the config's
  camera: str = "gripperPOV"  # the policy camera (wrist); e.g. "corner2" for third-person
  image_size: int = 64  # frames and masks, pixels
  pretrain_steps: int = 2000
  finetune_steps: int = 1000  # B: every arm's budget (the compute-matched arm adds pretrain_steps)
  batch_size: int = 32
  eval_max_steps: int = 200  # rollout length limit; 0: 2.5 x the task's longest few-shot demo
  collect_max_steps: int = 0  # the expert's episode limit; 0: max(eval_max_steps, 200)
  workers: int = 2  # collection processes
  eval_workers: int = 2  # evaluation processes (clients of one batching server), if eval_envs=0
  # Environments of the evaluating process itself, each query round answered by one batched
  # policy call (sim/parallel.py): no server, no worker processes to start; 0: eval_workers.
  eval_envs: int = 2
  # Train a cell's seeds together, one process and one compiled step vmapped over them
  # (train.ensemble, training/ensemble.py), each seed an ordinary run; False: one by one.
  seeds_together: bool = True
  collect_seed: int = 0  # layout seeds of the demos (evaluation uses disjoint ones)
  # Keep each finished pre-training with the results (studies/priors.py), and fine-tune from the
  # kept one wherever it exists: a rerun on an empty runs/ does not pre-train again.
  publish_priors: bool = False
  num_videos: int = 2  # rollout videos per cell (first seed, in-domain only)
  # The compute-matched arm's own curve on the test layouts: its runs of these seeds keep their
  # checkpoints at these steps (train.keep_period), and each is evaluated in-domain as the final
  # one is (stage "curve"), on the main task.
  matched_curve_steps: tuple[int, ...] = ()
  matched_curve_seeds: tuple[int, ...] = ()

  @property
  def name(self) -> str:
    return pathlib.Path(self.out_dir).name

  @property
  def results(self) -> pathlib.Path:
    return pathlib.Path(self.results_dir or self.out_dir)

  def variants_for(self, task: str) -> tuple[str, ...]:
    if self.eval_tasks and task != self.eval_tasks[0] and self.secondary_variants:
      return self.secondary_variants
    return self.variants


def image_key(camera: str) -> str:
  return "wrist_image_left" if camera == "gripperPOV" else "exterior_image_1_left"


def check(study: StudyConfig) -> None:
  """The config's mistakes, before anything runs."""
  names = [*study.variants, *study.secondary_variants, *study.scaling_variants]
  if unknown := sorted(set(names) - set(VARIANTS)):
    raise UserError(f"unknown variants {unknown}", f"choose from {', '.join(VARIANTS)}")
  if study.pilot_tasks and not study.pilot_steps:
    raise UserError("pilot_tasks without pilot_steps", "give the budgets the pilot evaluates")
  if study.perturbations:
    from controlvla_jax.sim import perturb  # imports MuJoCo: only for a study that perturbs

    if bad := sorted(set(study.perturbations) - set(perturb.PERTURBATIONS)):
      raise UserError(f"unknown perturbations {bad}", f"choose from {perturb.PERTURBATIONS}")


def budget(study: StudyConfig, variant: str) -> int:
  """The training steps of `variant`'s cells: B, plus the pre-training's for the compute-matched
  arm."""
  return study.finetune_steps + (study.pretrain_steps if VARIANTS[variant].extra_steps else 0)


def fewshot_tasks(study: StudyConfig) -> list[str]:
  """The tasks with a few-shot set of their own: the held-out, scaling and pilot tasks."""
  scaling = [study.scaling_task] if study.scaling_task else []
  return list(dict.fromkeys([*study.eval_tasks, *scaling, *study.pilot_tasks]))


def slug(task: str) -> str:
  """'bin-picking-v3' -> 'bin_picking': the task's part of folder and dataset names."""
  return task.replace("-v3", "").replace("-", "_")
