"""One-factor sweeps of a from-scratch policy on one task: train each arm, evaluate it closed loop.

A sweep answers "what makes the policy learn this task?": every arm is the base experiment with
one thing changed (a typed function of the config, never an override string), trained from
scratch on the same few demos and evaluated on the same validation layouts (disjoint from the
demos' and from the study's test layouts). Each (arm, seed) is one line of `results.jsonl`,
written when it finishes, so a stopped sweep resumes at the next cell; training runs resume from
their checkpoints. `report` turns the lines into a markdown table with intervals.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time
from collections.abc import Callable

from controlvla_jax import config as config_lib
from controlvla_jax.config import ExperimentConfig
from controlvla_jax.data import rlds
from controlvla_jax.sim import evaluate
from controlvla_jax.studies.grid import Grid
from controlvla_jax.studies.runs import finished
from controlvla_jax.studies.study_config import image_key

VALIDATION_LAYOUTS = 2_000_000  # validation trials' layout seeds start here (tests: 1,000,000)


Change = Callable[[ExperimentConfig], ExperimentConfig]


def edit(section: str, **values) -> Change:
  """An arm's change that sets fields of one config section: `edit("model.vision", keypoints=32)`,
  `edit("data", action_stats="per_step")`. Unknown sections or fields fail when it is applied."""
  names = section.split(".")

  def change(cfg: ExperimentConfig) -> ExperimentConfig:
    def set_in(node, rest):
      if not rest:
        return dataclasses.replace(node, **values)
      return dataclasses.replace(node, **{rest[0]: set_in(getattr(node, rest[0]), rest[1:])})

    return set_in(cfg, names)

  return change


def chain(*changes: Change) -> Change:
  """The changes applied in order."""

  def change(cfg: ExperimentConfig) -> ExperimentConfig:
    for fn in changes:
      cfg = fn(cfg)
    return cfg

  return change


@dataclasses.dataclass(frozen=True)
class Arm:
  name: str
  what: str  # the one thing this arm changes, for the table
  change: Change = lambda cfg: cfg
  count: int | None = None  # actions executed per chunk (None: evaluate.COUNT)
  trained_as: str | None = None  # evaluate another arm's runs (an execution-only change)
  curve: tuple[int, ...] = ()  # also evaluate the checkpoints of these steps (a budget curve)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
  out_dir: str  # everything the sweep writes
  base: str  # the experiment every arm starts from (configs/<base>.py)
  task: str  # Meta-World task
  arms: tuple[Arm, ...]
  camera: str = "gripperPOV"
  image_size: int = 64
  demos: int = 10  # training demos (layout seeds 0 .. demos-1)
  seeds: tuple[int, ...] = (0,)  # training seeds per arm
  trials: int = 20  # validation rollouts per (arm, seed)
  steps: int = 3000  # optimizer steps per run
  batch_size: int = 32
  max_steps: int = 300  # rollout cap (at least 2.5x the longest demo)
  layouts: str = "validation"  # "validation" (diagnosis, pilots) or "test" (held-out results)
  data_dir: str | None = (
    None  # where the demos are (collected there if missing); None: out_dir/data
  )
  workers: int = 2  # collection processes (1: in this process)


def dataset_name(sweep: SweepConfig) -> str:
  return f"{sweep.task.replace('-v3', '').replace('-', '_')}_{sweep.camera}_{sweep.image_size}"


def arm_config(sweep: SweepConfig, arm: Arm, seed: int) -> ExperimentConfig:
  """The base experiment on the sweep's data, seed and budget, then the arm's change."""
  cfg = config_lib.get(sweep.base)
  data = _data_dir(sweep)
  spec = config_lib.DatasetSpec(dataset_name(sweep), str(data), split=f"train[:{sweep.demos}]")
  cfg = dataclasses.replace(
    cfg,
    model=cfg.model.replace(
      vision=dataclasses.replace(cfg.model.vision, image_size=sweep.image_size)
    ),
    data=dataclasses.replace(
      cfg.data,
      datasets=(spec,),
      batch_size=sweep.batch_size,
      image_key=image_key(sweep.camera),
      seed=seed,
    ),
    train=dataclasses.replace(
      cfg.train,
      steps=sweep.steps,
      seed=seed,
      workdir=str(pathlib.Path(sweep.out_dir) / "runs" / f"{arm.trained_as or arm.name}_s{seed}"),
      checkpoint_every=min(arm.curve or (sweep.steps,)),
      keep_checkpoints=len(arm.curve) + 1,
    ),
  )
  if arm.trained_as:
    arm = next(a for a in sweep.arms if a.name == arm.trained_as)
  return arm.change(cfg)


def _data_dir(sweep: SweepConfig) -> pathlib.Path:
  return pathlib.Path(sweep.data_dir or pathlib.Path(sweep.out_dir) / "data")


def layout_base(sweep: SweepConfig) -> int:
  bases = {"validation": VALIDATION_LAYOUTS, "test": evaluate.EVAL_SEED_OFFSET}
  if sweep.layouts not in bases:
    raise ValueError(f"layouts={sweep.layouts!r}; use one of {sorted(bases)}")
  return bases[sweep.layouts]


def collect(sweep: SweepConfig) -> None:
  # sim.collect imports MuJoCo, which must come after TensorFlow (`run`): not at module level.
  from controlvla_jax.sim import collect as collect_lib

  data = _data_dir(sweep)
  if not (data / f"{dataset_name(sweep)}.collection.json").exists():
    settings = collect_lib.Settings(camera=sweep.camera, image_size=sweep.image_size)
    collect_lib.collect(
      (sweep.task,), sweep.demos, 0, str(data), dataset_name(sweep), settings, sweep.workers
    )


def run_cell(sweep: SweepConfig, arm: Arm, seed: int, done: set) -> list[dict]:
  """Trains (or resumes) one arm's run and evaluates it (at each step of its curve, and at the
  end); returns the results lines not in `done`."""
  # The trainer imports TensorFlow's data stack and the whole model: only where a run trains.
  from controlvla_jax.training import trainer

  cfg = arm_config(sweep, arm, seed)
  start = time.time()
  if not finished(pathlib.Path(cfg.train.workdir), cfg.train.steps):
    trainer.train(cfg, "pretrain")
  train_s = _train_seconds(cfg.train.workdir, time.time() - start)
  steps = sorted({*arm.curve, cfg.train.steps})
  return [
    evaluate_cell(sweep, arm, seed, cfg, step, train_s * step / cfg.train.steps)
    for step in steps
    if (arm.name, seed, step) not in done
  ]


def evaluate_cell(sweep: SweepConfig, arm: Arm, seed: int, cfg, step: int, train_s: float) -> dict:
  """One results line: checkpoint `step` of the arm's run on the sweep's layouts."""
  start = time.time()
  res = evaluate.evaluate(
    cfg.train.workdir,
    sweep.task,
    sweep.trials,
    camera=sweep.camera,
    seed=seed,
    max_steps=sweep.max_steps,
    layout_base=layout_base(sweep),
    count=arm.count or evaluate.COUNT,
    progress=False,
    step=step,
  )
  eval_s = time.time() - start
  return {
    "sweep": pathlib.Path(sweep.out_dir).name,
    "task": sweep.task,
    "camera": sweep.camera,
    "demos": sweep.demos,
    "arm": arm.name,
    "what": arm.what,
    "seed": seed,
    "successes": res.successes,
    "trials": len(res.trials),
    "steps": step,
    "train_s": round(train_s, 1),
    "eval_s_per_trial": round(eval_s / len(res.trials), 2),
    "load": round(os.getloadavg()[0], 2),
    "mode": "scratch",
    "layouts": sweep.layouts,
    "trial_steps": [t.steps for t in res.trials],
  }


def _train_seconds(workdir: str, measured: float) -> float:
  """Training wall time: from the run's own log when it was trained earlier (or elsewhere)."""
  path = pathlib.Path(workdir) / "train_seconds.txt"
  if measured > 5.0 or not path.exists():
    path.write_text(f"{measured:.1f}\n")
    return measured
  return float(path.read_text())


def results(sweep: SweepConfig) -> Grid:
  """The sweep's results file: one line per (arm, seed, evaluated step)."""
  return Grid(
    pathlib.Path(sweep.out_dir) / "results.jsonl", lambda r: (r["arm"], r["seed"], r["steps"])
  )


def run(sweep: SweepConfig, only: tuple[str, ...] = ()) -> pathlib.Path:
  """Runs (or resumes) every (arm, seed) cell, or those of the arms named in `only`; returns the
  path of the markdown table (of every arm's results)."""
  names = [a.name for a in sweep.arms]
  if unknown := [n for n in only if n not in names]:
    raise ValueError(f"no arm {unknown} in this sweep; its arms: {', '.join(names)}")

  rlds.import_tf()  # before any rendering in this process (see sim/camera.py)
  out = pathlib.Path(sweep.out_dir)
  out.mkdir(parents=True, exist_ok=True)
  grid = results(sweep)
  done = grid.done()
  collect(sweep)
  for arm in sweep.arms:
    if only and arm.name not in only:
      continue
    for seed in sweep.seeds:
      if {(arm.name, seed, s) for s in {*arm.curve, _steps(sweep, arm)}} <= done:
        continue
      for row in run_cell(sweep, arm, seed, done):
        grid.add([row])
        print(
          f"{arm.name} seed {seed} step {row['steps']}: {row['successes']}/{row['trials']} "
          f"(train {row['train_s']:.0f} s, {row['eval_s_per_trial']:.1f} s/trial, "
          f"load {row['load']})",
          flush=True,
        )
  path = out / "table.md"
  path.write_text(report(sweep, grid.rows()))
  return path


def _steps(sweep: SweepConfig, arm: Arm) -> int:
  return arm_config(sweep, arm, 0).train.steps


def report(sweep: SweepConfig, rows: list[dict]) -> str:
  """The results lines as a table: one row per arm and evaluated step, seeds pooled."""
  lines = [
    f"{sweep.task}, {sweep.camera} {sweep.image_size} px, {sweep.demos} demos, from scratch, "
    f"batch {sweep.batch_size}, {sweep.trials} {sweep.layouts} layouts per seed, EMA weights",
    "",
    "| arm | what changes | steps | seeds | success | 95% interval | train s | s/trial | load |",
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for arm in sweep.arms:
    for step in sorted({r["steps"] for r in rows if r["arm"] == arm.name}):
      lines.append(
        _row(arm, step, [r for r in rows if r["arm"] == arm.name and r["steps"] == step])
      )
  return "\n".join(lines) + "\n"


def _row(arm: Arm, step: int, mine: list[dict]) -> str:
  k, n = sum(r["successes"] for r in mine), sum(r["trials"] for r in mine)
  lo, hi = evaluate.wilson_interval(k, n)
  per_seed = ", ".join(f"{r['successes']}/{r['trials']}" for r in mine)
  train_s, per_trial, load = (
    sum(r[key] for r in mine) / len(mine) for key in ("train_s", "eval_s_per_trial", "load")
  )
  return (
    f"| {arm.name} | {arm.what} | {step} | {per_seed} | {k / n:.0%} | [{lo:.0%}, {hi:.0%}] "
    f"| {train_s:.0f} | {per_trial:.1f} | {load:.1f} |"
  )
