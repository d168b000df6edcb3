"""The paper's comparison in simulation: pre-train on many tasks, fine-tune each variant on few
demos of held-out tasks, evaluate closed loop, and write every rollout to the trials file.

The stages, in the order `run` takes them (each writes its outputs under `out_dir` and is skipped
when they exist, so a study that was stopped resumes where it was):
  1. datasets: the pre-training corpus and one few-shot set per held-out task
     (studies/datasets.py);
  2. the pilot (`pilot_tasks`): the from-scratch baseline, exactly as the study trains it, on
     validation layouts at several step counts; it decides the budget B and the study's tasks;
  3. pre-training (one run per action head the arms use: `runs/pretrain`, `runs/pretrain_flow`)
     and the prior check: the pre-trained policy on some of its own training tasks;
  4. every cell (task, demos, variant, seed): fine-tuning (studies/runs.py) and evaluation on
     held-out test layouts, the same layouts for every arm of a seed (paired), in-domain and
     under each appearance perturbation on the first task.
The report (studies/report.py) and its figures (studies/plots.py) are separate steps over the
trials file: the runner does not write them (`controlvla study` runs them after it).

Every rollout is one line of `<results_dir>/trials.jsonl` (studies/trials.py), appended when its
cell's evaluation ends; a cell is done when its lines are there.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import time

from controlvla_jax.data import rlds
from controlvla_jax.sim import evaluate
from controlvla_jax.studies import datasets, losses, priors, runs
from controlvla_jax.studies.cells import cell_done, cell_keys, cell_run, select
from controlvla_jax.studies.claims import claim
from controlvla_jax.studies.shard_queue import queue
from controlvla_jax.studies.study_config import StudyConfig, check, slug
from controlvla_jax.studies.sweep import VALIDATION_LAYOUTS
from controlvla_jax.studies.trials import trial_rows, trials
from controlvla_jax.studies.variants import BASELINE, VARIANTS


def run(
  study: StudyConfig,
  shard: tuple[int, int] = (0, 1),
  deadline: float | None = None,
  only: tuple[str, ...] = (),
) -> float:
  """Runs (or resumes) the whole study, or shard k of n of it; returns its wall time in seconds.
  With a `deadline` (a time.time()), the shard takes only cells that fit before it; with `only`
  (glob patterns over "task/demos/variant/seed"), only the cells that match one (`queue`).

  Shards are processes that share the study (`controlvla study --shard k/n`; a training process
  leaves part of a CPU host idle, and each GPU can take one): shard 0 collects the data,
  pre-trains the diffusion head and checks the prior, shard 1 % n pre-trains another head;
  pilot runs are dealt round-robin. The cells are one queue (studies/shard_queue.py).
  """
  check(study)
  select(study, only)  # a pattern that matches no cell is an error before any work
  k = shard[0]
  # TensorFlow must be loaded before MuJoCo opens a rendering context in this process (Mesa's
  # and TF's LLVM copies clash the other way round); training loads it, evaluation renders.
  rlds.import_tf()
  pathlib.Path(study.out_dir).mkdir(parents=True, exist_ok=True)
  study.results.mkdir(parents=True, exist_ok=True)
  t0 = time.time()
  if k == 0:
    (study.results / "study.json").write_text(json.dumps(dataclasses.asdict(study), indent=1))
    datasets.collect_data(study)
    datasets.check_data(study)
  else:
    _wait(lambda: datasets.collected(study), "shard 0's datasets")
  done = trials(study).done()
  if study.pilot_tasks:
    run_pilot(study, done, shard)
  if k == 0:
    run_prior_check(study, done, runs.pretrain(study, "diffusion"))
  if not study.eval_tasks:  # the pilot decides them (and B): its curve is in the report
    print("\nno eval_tasks yet: choose them and B from the pilot, then run again")
    return time.time() - t0
  for cell, done in queue(study, shard, deadline=deadline, only=only):
    run_cell(study, done, cell, k, only)
  losses.keep_all(study)
  return time.time() - t0


def run_cell(
  study: StudyConfig, done: set, cell: tuple, shard: int = 0, only: tuple[str, ...] = ()
) -> None:
  """Fine-tunes one cell (pre-training its head first where it is missing) and evaluates it,
  in-domain and under its perturbations, unless its trials are already there. With
  `study.seeds_together`, the cell's other seeds that nobody holds and that stand where it
  stands (`seed_group`) are trained with it as one ensemble and evaluated after it."""
  if cell_done(study, cell, done):
    return
  task, demos, variant, _ = cell
  v = VARIANTS[variant]
  pre = runs.pretrain(study, v.head) if v.pretrained else None
  with contextlib.ExitStack() as held:
    group = seed_group(study, done, cell, shard, only, held)
    cfgs = [runs.finetune_config(study, *c)[0] for c in group]
    runs.train_cells(cfgs, variant, pre)
    for c in group:
      evaluate_cell(study, done, c, pre)


def seed_group(
  study: StudyConfig, done: set, cell: tuple, shard: int, only: tuple, held: contextlib.ExitStack
) -> list[tuple]:
  """`cell` and, with `study.seeds_together`, the cells of its other seeds (of those `only`
  selects) that are not done, whose fine-tuning config differs from its own only in the seed
  (a curve seed keeps other checkpoints), whose run stands at its run's step, and whose claim
  this process takes (held in `held` until the group is evaluated)."""
  if not study.seeds_together:
    return [cell]
  task, demos, variant, seed = cell
  mine = runs.finetune_config(study, *cell)[0]
  at = priors.newest_step(cell_run(study, *cell))
  group = [cell]
  for other in select(study, only):
    if other[:3] != (task, demos, variant) or other.seed == seed or cell_done(study, other, done):
      continue
    cfg = runs.finetune_config(study, *other)[0]
    if not runs.same_but_seeds(cfg, mine) or priors.newest_step(cell_run(study, *other)) != at:
      continue
    if held.enter_context(claim(study, other, shard)):
      group.append(tuple(other))
  return group


def evaluate_cell(study: StudyConfig, done: set, cell: tuple, pre: pathlib.Path | None) -> None:
  """Every evaluation of a trained cell that is not done yet (`cell_keys`)."""
  task, demos, variant, seed = cell
  run_dir = cell_run(study, *cell)
  prior = {"prior": priors.fingerprint(pre) if pre else None}
  for key in cell_keys(study, cell):
    base = evaluate.EVAL_SEED_OFFSET
    if key[0] == "curve":  # an earlier checkpoint of the run, on the same layouts
      _evaluate(study, done, key, run_dir, study.trials, base, extra=prior, step=key[-1])
      continue
    first = seed == study.seeds[0] and key[5] is None
    videos = study.results / "videos" / f"{slug(task)}_{demos}_{variant}" if first else None
    _evaluate(study, done, key, run_dir, study.trials, base, extra=prior, videos=videos)


def run_pilot(study: StudyConfig, done: set, shard: tuple[int, int] = (0, 1)) -> None:
  todo = [(t, s) for t in study.pilot_tasks for s in study.pilot_seeds]
  for task, seed in todo[shard[0] :: shard[1]]:
    keys = [("pilot", task, study.pilot_demos, BASELINE, seed, None, s) for s in study.pilot_steps]
    if all(key in done for key in keys):
      continue
    cfg, run_dir = runs.pilot_config(study, task, seed)
    runs.train_cell(cfg, BASELINE, None)
    for key in sorted(keys, key=lambda key: key[-1]):
      _evaluate(study, done, key, run_dir, study.pilot_trials, VALIDATION_LAYOUTS, step=key[-1])


def run_prior_check(study: StudyConfig, done: set, pretrained: pathlib.Path) -> None:
  """The pre-trained policy on some of its own training tasks (held-out layouts of them): if it
  solves none, pre-training is not a variable of the study."""
  for task in study.prior_tasks:
    key = ("prior", task, study.pretrain_episodes, "pretrained", 0, None, study.pretrain_steps)
    base = evaluate.EVAL_SEED_OFFSET
    extra = {"prior": priors.fingerprint(pretrained)}
    _evaluate(study, done, key, pretrained, study.prior_trials, base, extra=extra)


def evaluate_run(
  study: StudyConfig,
  key: tuple,
  run_dir: pathlib.Path,
  trials_: int,
  layout_base: int,
  videos: pathlib.Path | None = None,
  step: int | None = None,
  progress: bool = False,
  url: str | None = None,
):
  """`trials_` rollouts of `run_dir` (its EMA weights at `step`, the last by default) as the
  evaluation `key` runs them: its task, seed and perturbation, the study's camera, rollout cap and
  environments (or workers), layouts from `layout_base` on (through the server at `url`, with
  the study's workers, where one already serves that policy); returns `evaluate.evaluate`'s
  result."""
  _, task, _, _, seed, perturbation, _ = key
  return evaluate.evaluate(
    str(run_dir),
    task,
    trials_,
    camera=study.camera,
    seed=seed,
    max_steps=datasets.max_steps(study, task),
    video_dir=videos and str(videos),
    num_videos=study.num_videos,
    layout_base=layout_base,
    perturbation=perturbation,
    step=step,
    progress=progress,
    workers=study.eval_workers if url or not study.eval_envs else 1,
    envs=1 if url else study.eval_envs or 1,
    url=url,
  )


def _evaluate(
  study: StudyConfig,
  done: set,
  key: tuple,
  run_dir,
  trials_: int,
  layout_base: int,
  extra=None,
  **how,
) -> None:
  """`evaluate_run` (`how`: its videos and step) unless the evaluation `key` is done; appends its
  trial lines (with `extra`'s fields)."""
  if key in done:
    return
  stage, task, demos, variant, seed, perturbation, _ = key
  start = time.time()
  res = evaluate_run(study, key, run_dir, trials_, layout_base, **how)
  took = time.time() - start
  extra = {
    **(extra or {}),
    "data": datasets.task_data(study, task),
    "train_s": runs.train_seconds(run_dir),
    "eval_s_per_trial": round(took / max(trials_, 1), 2),
    # The engine the times were measured on (studies/status.py estimates from these first).
    "eval_envs": study.eval_envs,
    "train_seeds": runs.trained_together(run_dir),
    "load": round(os.getloadavg()[0], 2),
  }
  trials(study).add(trial_rows(study, key, res, layout_base, extra))
  done.add(key)
  where = f" ({perturbation})" if perturbation else ""
  print(
    f"{stage} {task} {demos} demos {variant} seed {seed} step {key[-1]}{where}: "
    f"{res.successes}/{len(res.trials)} ({took / max(trials_, 1):.1f} s/trial)",
    flush=True,
  )


def _wait(ready, what: str, every_s: float = 30.0) -> None:
  if not ready():
    print(f"waiting for {what}", flush=True)
  while not ready():
    time.sleep(every_s)
