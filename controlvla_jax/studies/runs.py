"""The study's training runs: the experiment config of every run it trains (pre-training per
action head, each cell's fine-tuning, the pilot's baseline), derived from the study's base
configs, and training them with their wall time recorded.

Run folders: `<out_dir>/runs/pretrain` (the diffusion head's), `runs/pretrain_<head>`,
`runs/<task>_<demos>_<variant>_s<seed>` (studies/cells.py), `runs/pilot/...`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import pathlib
import time

from controlvla_jax import config as config_lib
from controlvla_jax.sim import tasks as task_lib
from controlvla_jax.studies import priors
from controlvla_jax.studies.cells import cell_run, curve_steps
from controlvla_jax.studies.claims import exclusive
from controlvla_jax.studies.study_config import StudyConfig, budget, image_key, slug
from controlvla_jax.studies.variants import BASELINE, VARIANTS


def pretrain(study: StudyConfig, head: str = "diffusion") -> pathlib.Path:
  """The pre-trained policy of `head`: the study's kept prior where it has one (studies/
  priors.py), else its pre-training run, trained (or resumed) here first and then kept if the
  study keeps its priors."""
  cfg = pretrain_config(study, head)
  if kept := priors.find(study.results, head, cfg):
    return kept
  run = pathlib.Path(cfg.train.workdir)
  train(cfg, "pretrain")
  if study.publish_priors:
    extra = {"train_s": train_seconds(run), "recipe": _recipe(study)}
    return priors.publish(study.results, head, run, extra)
  return run


def pretrain_config(study: StudyConfig, head: str):
  run = pretrain_dir(study, head)
  cfg = on_data(
    config_lib.get(study.pretrain_config), study, "pretrain", "train", 0, run, study.pretrain_steps
  )
  return dataclasses.replace(cfg, model=cfg.model.replace(head=head))


def prior_ready(study: StudyConfig, head: str) -> bool:
  """Whether `head`'s pre-trained policy is there (kept, or its run finished)."""
  if (priors.kept_dir(study.results, head) / priors.RECORD).exists():
    return True
  return finished(pretrain_dir(study, head), study.pretrain_steps)


def _recipe(study: StudyConfig) -> dict:
  """The study settings a prior's data came from (its config.json has the training's)."""
  names = ("pretrain_tasks", "pretrain_episodes", "collect_seed", "collect_max_steps", "camera")
  return {name: getattr(study, name) for name in names}


def pretrain_dir(study: StudyConfig, head: str) -> pathlib.Path:
  """runs/pretrain (the diffusion head's, where it always was), runs/pretrain_<head> else."""
  name = "pretrain" if head == "diffusion" else f"pretrain_{head}"
  return pathlib.Path(study.out_dir) / "runs" / name


def on_data(
  cfg, study: StudyConfig, dataset: str, split: str, seed: int, run: pathlib.Path, steps: int
):
  """`cfg` on one of the study's datasets, camera, image size, seed, budget and run directory."""
  data_dir = str(pathlib.Path(study.out_dir) / "data")
  vision = dataclasses.replace(cfg.model.vision, image_size=study.image_size)
  return dataclasses.replace(
    cfg,
    model=cfg.model.replace(vision=vision),
    data=dataclasses.replace(
      cfg.data,
      datasets=(config_lib.DatasetSpec(dataset, data_dir, split=split),),
      batch_size=study.batch_size,
      image_key=image_key(study.camera),
      seed=seed,
    ),
    train=dataclasses.replace(
      cfg.train,
      workdir=str(run),
      steps=steps,
      seed=seed,
      checkpoint_every=min(cfg.train.checkpoint_every, steps),
    ),
  )


def finetune_config(
  study: StudyConfig,
  task: str,
  demos: int,
  variant: str,
  seed: int,
  steps: int | None = None,
  run: pathlib.Path | None = None,
):
  """The experiment of one cell (`steps` and `run` default to the cell's budget and run dir)."""
  v = VARIANTS[variant]
  run = run or cell_run(study, task, demos, variant, seed)
  if steps is None:
    steps = budget(study, variant)
  spec = task_lib.get(task)
  cfg = on_data(
    config_lib.get(study.finetune_config),
    study,
    f"fewshot_{slug(task)}",
    f"train[:{demos}]",
    seed,
    run,
    steps,
  )
  objects = dataclasses.replace(cfg.model.objects, num_objects=len(spec.objects))
  lr = study.finetune_lr if v.pretrained else study.scratch_lr
  optim = dataclasses.replace(cfg.optim, lr=lr, vision_lr=lr) if lr else cfg.optim
  cfg = dataclasses.replace(
    cfg,
    model=cfg.model.replace(
      object_branch=v.branch, zero_init_control=v.zero_init, objects=objects, head=v.head
    ),
    finetune=dataclasses.replace(cfg.finetune, mode=v.mode, use_pretrained=v.pretrained),
    optim=optim,
    task=spec.instruction,
    object_names=tuple(spec.objects),
  )
  if curve_steps(study, (task, demos, variant, seed)):
    keep = math.gcd(*study.matched_curve_steps)
    every = math.gcd(cfg.train.checkpoint_every, keep)  # a kept step must be a written one
    train_ = dataclasses.replace(cfg.train, keep_period=keep, checkpoint_every=every)
    cfg = dataclasses.replace(cfg, train=train_)
  return config_lib.validate(cfg), run


def pilot_run(study: StudyConfig, task: str, seed: int) -> pathlib.Path:
  name = f"{slug(task)}_{study.pilot_demos}_{BASELINE}_s{seed}"
  return pathlib.Path(study.out_dir) / "runs" / "pilot" / name


def pilot_config(study: StudyConfig, task: str, seed: int):
  """The baseline exactly as a study cell trains it, for the pilot's longest budget, with a
  checkpoint at each of the pilot's budgets."""
  steps = max(study.pilot_steps)
  cfg, run = finetune_config(
    study, task, study.pilot_demos, BASELINE, seed, steps, pilot_run(study, task, seed)
  )
  every = math.gcd(*study.pilot_steps)
  train_ = dataclasses.replace(cfg.train, checkpoint_every=every, keep_checkpoints=steps // every)
  return dataclasses.replace(cfg, train=train_), run


def train_cell(cfg, variant: str, pretrained: pathlib.Path | None) -> None:
  """Fine-tunes (or resumes) one cell's run. Pre-trained variants keep the pre-training's norm
  statistics (their actions are learned in that scale); from-scratch variants compute the
  few-shot data's own."""
  start = str(pretrained) if VARIANTS[variant].pretrained else None
  train(cfg, "finetune", pretrained=start)


def same_but_seeds(a, b) -> bool:
  """Whether two fine-tuning configs differ at most in their seeds and run directories: what
  one ensemble may train together (training/ensemble.py `check_members`)."""

  def common(c):
    train = dataclasses.replace(c.train, seed=0, workdir="", ensemble=1)
    return dataclasses.replace(c, train=train, data=dataclasses.replace(c.data, seed=0))

  return common(a) == common(b)


def train_cells(cfgs: list, variant: str, pretrained: pathlib.Path | None) -> None:
  """Fine-tunes (or resumes) several seeds of one cell together (`train.ensemble`: one process,
  one compiled step vmapped over the seeds; training/ensemble.py), each an ordinary run
  directory, under every run's training lock; one config trains as `train_cell` does. Each
  member's train_seconds.json gets its share of the wall time (the wall time / S), what
  `controlvla study --status` estimates a seed's cell from."""
  if len(cfgs) == 1:
    return train_cell(cfgs[0], variant, pretrained)
  from controlvla_jax.training import ensemble

  start = str(pretrained) if VARIANTS[variant].pretrained else None
  runs_ = [pathlib.Path(c.train.workdir) for c in cfgs]
  with contextlib.ExitStack() as locks:
    for run in runs_:
      locks.enter_context(exclusive(run))
    todo = [c for c, run in zip(cfgs, runs_, strict=True) if not finished(run, c.train.steps)]
    if not todo:
      return
    t0, load, first = time.time(), os.getloadavg()[0], priors.newest_step(runs_[0])
    ensemble.train(todo, "finetune", pretrained=start)
    share = (time.time() - t0) / len(todo)
    for c in todo:
      _record(pathlib.Path(c.train.workdir), c.train.steps, share, load, first, len(todo))


def train(cfg, stage: str, **how) -> None:
  """Trains `cfg`'s run to its last step under its training lock, unless it is there already,
  and records the wall time (`timed`)."""
  # The trainer imports TensorFlow's data stack and the whole model: only where a run trains.
  from controlvla_jax.training import trainer

  run = pathlib.Path(cfg.train.workdir)
  with exclusive(run):
    if not finished(run, cfg.train.steps):
      timed(run, cfg.train.steps, lambda: trainer.train(cfg, stage, **how))


def timed(run: pathlib.Path, steps: int, train_fn) -> None:
  """Runs `train_fn` (to step `steps`) and adds its wall time, the load and the steps it covered
  to run/train_seconds.json. A run resumed from a checkpoint adds its part; a part that was
  stopped before it finished is not there (it left no record), which `train_seconds` accounts
  for."""
  start, load, first = time.time(), os.getloadavg()[0], priors.newest_step(run)
  train_fn()
  _record(run, steps, time.time() - start, load, first)


def _record(run: pathlib.Path, steps: int, took: float, load: float, first: int, seeds=1) -> None:
  """Adds one part (`took` seconds from step `first` to `steps`, at `load`; one of `seeds`
  trained together) to run/train_seconds.json."""
  path = run / "train_seconds.json"
  old = json.loads(path.read_text()) if path.exists() else {"seconds": 0.0, "parts": []}
  old["seconds"] = round(old["seconds"] + took, 1)
  part = {"seconds": round(took, 1), "load": round(load, 2), "steps": [first, steps]}
  old["parts"].append(part | ({"ensemble": seeds} if seeds > 1 else {}))
  old["total_steps"] = steps
  path.write_text(json.dumps(old))


def train_seconds(run: pathlib.Path) -> float | None:
  """The run's training wall time: the measured parts, scaled to every step when a stopped part
  left steps unmeasured (seconds per measured step x steps). Older records without step ranges
  give their measured seconds."""
  path = pathlib.Path(run) / "train_seconds.json"
  if not path.exists():
    return None
  record = json.loads(path.read_text())
  ranges = [p["steps"] for p in record["parts"] if "steps" in p]
  if len(ranges) != len(record["parts"]) or not ranges:
    return record["seconds"]
  measured = sum(b - a for a, b in ranges)
  total = record.get("total_steps", max(b for _, b in ranges))
  return round(record["seconds"] * total / measured, 1) if measured else record["seconds"]


def trained_together(run: pathlib.Path) -> int | None:
  """How many seeds the run's last training part trained in one ensemble (1: alone; None: no
  record)."""
  path = pathlib.Path(run) / "train_seconds.json"
  if not path.exists():
    return None
  parts = json.loads(path.read_text())["parts"]
  return parts[-1].get("ensemble", 1) if parts else None


def finished(run: pathlib.Path, steps: int) -> bool:
  """A run is done when its newest checkpoint is at its last step."""
  return priors.newest_step(run) >= steps
