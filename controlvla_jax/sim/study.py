"""The paper's comparison in simulation: pre-train on many tasks, fine-tune each variant on few
demos of held-out tasks, evaluate closed loop, and report with intervals and tests.

The stages, in the order `run` takes them (each writes its outputs under `out_dir` and is skipped
when they exist, so a study that was stopped resumes where it was):
  1. datasets: the pre-training corpus and one few-shot set per held-out task (`collect_data`);
  2. the pilot (`pilot_tasks`): the from-scratch baseline, exactly as the study trains it, on
     validation layouts at several step counts; it decides the budget B and the study's tasks;
  3. pre-training (one run per action head the arms use: `runs/pretrain`, `runs/pretrain_flow`)
     and the prior check: the pre-trained policy on some of its own training tasks;
  4. every cell (task, demos, variant, seed): fine-tuning (`runs/<task>_<demos>_<variant>_s<seed>`)
     and evaluation on held-out test layouts, the same layouts for every arm of a seed (paired),
     in-domain and under each appearance perturbation on the first task;
  5. the report (sim/report.py): tables, tests, plots, from the trials file alone.

Every rollout is one line of `<results_dir>/trials.jsonl` (see `trial_rows`), appended when its
cell's evaluation ends; a cell is done when its lines are there.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import fnmatch
import json
import math
import os
import pathlib
import socket
import time

from controlvla_jax import config as config_lib
from controlvla_jax.sim import priors


@dataclasses.dataclass(frozen=True)
class Variant:
  """One arm: where its parameters start, whether it has the object branch, what trains."""

  pretrained: bool  # start from the pre-training run (False: from scratch)
  branch: bool  # the object branch (object tokens + control attention)
  mode: str = "full"  # finetune.mode (training/trainable.py); "full" is the paper's recipe
  zero_init: bool = True  # the control K/V start at zero
  extra_steps: bool = False  # add the pre-training's steps to the budget (compute-matched)
  head: str = "diffusion"  # model.head; a pre-trained flow arm starts from a flow pre-training


VARIANTS: dict[str, Variant] = {
  "controlvla": Variant(pretrained=True, branch=True),
  "no_object_branch": Variant(pretrained=True, branch=False),  # "w/o object-centric"
  "no_zero_init": Variant(pretrained=True, branch=True, zero_init=False),
  "branch_no_pretrain": Variant(pretrained=False, branch=True),  # "w/o pre-training"
  "dp_scratch": Variant(pretrained=False, branch=False),  # Diffusion Policy from scratch
  "branch_only": Variant(pretrained=True, branch=True, mode="branch"),  # gradient-masked preset
  "dp_scratch_matched": Variant(pretrained=False, branch=False, extra_steps=True),
  # The paper's ControlVLA@pi0: the same branch on a flow-matching head, and that head alone.
  "controlvla_flow": Variant(pretrained=True, branch=True, head="flow"),
  "flow_no_object_branch": Variant(pretrained=True, branch=False, head="flow"),
}
# The arms a study runs unless it names its own: the flow arms need a second pre-training, so
# a study takes them by naming them (variants=(..., "controlvla_flow", "flow_no_object_branch")).
DEFAULT_VARIANTS = tuple(k for k, v in VARIANTS.items() if v.head == "diffusion")
BASELINE = "dp_scratch"  # the arm the pilot trains
MATCHED = "dp_scratch_matched"  # the compute-matched arm (pre-training's steps + B)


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
  eval_workers: int = 2  # evaluation processes (clients of one batching server)
  collect_seed: int = 0  # layout seeds of the demos (evaluation uses disjoint ones)
  # Keep each finished pre-training with the results (sim/priors.py), and fine-tune from the kept
  # one wherever it exists: a rerun on an empty runs/ does not pre-train again.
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


def collect_data(study: StudyConfig) -> None:
  from controlvla_jax.sim import collect

  data = pathlib.Path(study.out_dir) / "data"
  limit = study.collect_max_steps or max(study.eval_max_steps, 200)
  settings = collect.Settings(camera=study.camera, image_size=study.image_size, max_steps=limit)
  sets = [("pretrain", study.pretrain_tasks, study.pretrain_episodes)]
  most = max(
    (
      *study.demos,
      *(study.scaling_demos if study.scaling_task else ()),
      *((study.pilot_demos,) if study.pilot_tasks else ()),
    ),
    default=0,
  )
  sets += [(f"fewshot_{_slug(t)}", (t,), most) for t in _fewshot_tasks(study)]
  for name, tasks, episodes in sets:
    manifest = data / f"{name}.collection.json"
    have = len(json.loads(manifest.read_text())["episodes"]) if manifest.exists() else 0
    if tasks and have < len(tasks) * episodes:  # a larger set resumes from the staged demos
      collect.collect(
        tasks, episodes, study.collect_seed, str(data), name, settings, workers=study.workers
      )


def data_path(study: StudyConfig) -> pathlib.Path:
  """The committed record of the study's data (`check_data`)."""
  return study.results / "data.json"


def data_digests(study: StudyConfig) -> dict:
  """{dataset: [[task, layout seed, digest], ...]} of every collected set (`set_digests`)."""
  data = pathlib.Path(study.out_dir) / "data"
  return {p.name.split(".")[0]: set_digests(p) for p in sorted(data.glob("*.collection.json"))}


def set_digests(manifest: pathlib.Path) -> list:
  """[[task, layout seed, digest], ...] of one set, from its manifest (an episode collected before
  manifests carried digests is digested from its staged file, and the manifest updated)."""
  from controlvla_jax.sim import staging

  m = json.loads(manifest.read_text())
  missing = [e for e in m["episodes"] if "digest" not in e]
  for e in missing:
    e["digest"] = staging.digest(
      staging.episode_path(manifest.parent / f"{m['name']}.staging", e["task"], e["seed"])
    )
  if missing:  # atomically: other shards read the manifest (`max_steps`)
    tmp = manifest.with_name(f"{manifest.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(m, indent=2))
    os.replace(tmp, manifest)
  return [[e["task"], e["seed"], e["digest"]] for e in m["episodes"]]


def data_fingerprint(episodes: list) -> str:
  import hashlib

  return hashlib.sha256(json.dumps(episodes).encode()).hexdigest()[:16]


def check_data(study: StudyConfig) -> list[str]:
  """Compares the data collected here with the data the committed results were made on
  (`data_path`, written by the first collection): returns (and prints) one line per dataset
  whose episodes differ, naming the first of them. Rendering and physics are deterministic, so
  a difference means another MuJoCo, Meta-World or renderer build, and cells trained on it are
  not replays of the committed ones (the trial lines' `data` says which data each cell saw)."""
  now = data_digests(study)
  path = data_path(study)
  if not path.exists():
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_data_json(now))
    return []
  before = json.loads(path.read_text())
  problems = []
  for name, episodes in now.items():
    old = {(t, s): d for t, s, d in before.get(name, [])}
    differ = [(t, s) for t, s, d in episodes if (t, s) in old and old[(t, s)] != d]
    if differ:
      first = ", ".join(f"{t} seed {s}" for t, s in differ[:3])
      problems.append(
        f"data {name}: {len(differ)} of {len(episodes)} episodes differ from the committed "
        f"record {path} ({first}{', ...' if len(differ) > 3 else ''})"
      )
  added = {n: e for n, e in now.items() if n not in before}
  if added:  # a study that grew (another task): record the new sets
    path.write_text(_data_json({**before, **added}))
  for line in problems:
    print(f"warning: {line}", flush=True)
  return problems


def _data_json(sets: dict) -> str:
  """`data_path`'s text: one line per episode, so that a diff names the episodes."""
  body = [
    f"{json.dumps(name)}: [\n" + ",\n".join(f" {json.dumps(e)}" for e in eps) + "\n]"
    for name, eps in sets.items()
  ]
  return "{\n" + ",\n".join(body) + "\n}\n"


def task_data(study: StudyConfig, task: str) -> str | None:
  """The fingerprint of the set a cell on `task` trains on (its few-shot set; a pre-training
  task's: the corpus), for the trial lines."""
  name = f"fewshot_{_slug(task)}" if task in _fewshot_tasks(study) else "pretrain"
  manifest = pathlib.Path(study.out_dir) / "data" / f"{name}.collection.json"
  return data_fingerprint(set_digests(manifest)) if manifest.exists() else None


# Meta-World's episode limit (`max_path_length`): its environments refuse a step past it.
EPISODE_LIMIT = 500


def longest_demo(study: StudyConfig, task: str) -> int:
  """The longest expert episode of `task`'s few-shot collection (of the corpus, for a pre-training
  task). A failed expert run counts too (the collection keeps it; training drops it): the
  rule the study's trials ran under."""
  manifest = pathlib.Path(study.out_dir) / "data" / f"fewshot_{_slug(task)}.collection.json"
  if not manifest.exists():  # a pre-training task (the prior check): its corpus' demos
    manifest = pathlib.Path(study.out_dir) / "data" / "pretrain.collection.json"
  episodes = [e for e in json.loads(manifest.read_text())["episodes"] if e["task"] == task]
  return max(e["length"] for e in episodes)


def max_steps(study: StudyConfig, task: str) -> int:
  """The rollout cap on `task`: `eval_max_steps`, or where it is 0, 2.5 x the longest expert demo
  of the task's few-shot set, at most Meta-World's `EPISODE_LIMIT`."""
  if study.eval_max_steps:
    return study.eval_max_steps
  return min(EPISODE_LIMIT, math.ceil(2.5 * longest_demo(study, task)))


def pretrain(study: StudyConfig, head: str = "diffusion") -> pathlib.Path:
  """The pre-trained policy of `head`: the study's kept prior where it has one (sim/priors.py),
  else its pre-training run, trained (or resumed) here first and then kept if the study keeps
  its priors."""
  from controlvla_jax.training import trainer

  cfg = pretrain_config(study, head)
  if kept := priors.find(study.results, head, cfg):
    return kept
  run = pathlib.Path(cfg.train.workdir)
  with exclusive(run):
    if not finished(run, cfg.train.steps):
      _timed(run, cfg.train.steps, lambda: trainer.train(cfg, "pretrain"))
  if study.publish_priors:
    extra = {"train_s": train_seconds(run), "recipe": _recipe(study)}
    return priors.publish(study.results, head, run, extra)
  return run


def pretrain_config(study: StudyConfig, head: str):
  run = pretrain_dir(study, head)
  cfg = _on_data(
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


def _on_data(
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


def cell_run(study: StudyConfig, task: str, demos: int, variant: str, seed: int) -> pathlib.Path:
  """The run folder of one cell: <out_dir>/runs/<task>_<demos>_<variant>_s<seed>."""
  return pathlib.Path(study.out_dir) / "runs" / f"{_slug(task)}_{demos}_{variant}_s{seed}"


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
  from controlvla_jax.sim import tasks as task_lib

  v = VARIANTS[variant]
  run = run or cell_run(study, task, demos, variant, seed)
  if steps is None:
    steps = budget(study, variant)
  spec = task_lib.get(task)
  cfg = _on_data(
    config_lib.get(study.finetune_config),
    study,
    f"fewshot_{_slug(task)}",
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
    train = dataclasses.replace(cfg.train, keep_period=keep, checkpoint_every=every)
    cfg = dataclasses.replace(cfg, train=train)
  return config_lib.validate(cfg), run


def curve_steps(study: StudyConfig, cell: tuple) -> tuple[int, ...]:
  """The steps at which `cell` is evaluated besides its last: the compute-matched arm's curve on
  the main task for `matched_curve_seeds`, () for any other cell."""
  task, demos, variant, seed = cell
  main = bool(study.eval_tasks) and task == study.eval_tasks[0] and demos in study.demos
  ours = variant == MATCHED and seed in study.matched_curve_seeds and main
  return tuple(study.matched_curve_steps) if ours else ()


def finetune(
  study: StudyConfig,
  pretrained: pathlib.Path | None,
  task: str,
  demos: int,
  variant: str,
  seed: int,
) -> pathlib.Path:
  cfg, run = finetune_config(study, task, demos, variant, seed)
  _train_cell(cfg, variant, pretrained)
  return run


def _train_cell(cfg, variant: str, pretrained: pathlib.Path | None) -> None:
  from controlvla_jax.training import trainer

  run = pathlib.Path(cfg.train.workdir)
  with exclusive(run):
    if not finished(run, cfg.train.steps):
      # Pre-trained variants keep the pre-training's norm statistics (their actions are learned
      # in that scale); from-scratch variants compute the few-shot data's own.
      start = str(pretrained) if VARIANTS[variant].pretrained else None
      _timed(run, cfg.train.steps, lambda: trainer.train(cfg, "finetune", pretrained=start))


@contextlib.contextmanager
def exclusive(run: pathlib.Path):
  """Holds run/.train.lock (an flock, released when the process ends, however it ends): two
  shards never train one run at once; the second waits, then finds it finished."""
  run.mkdir(parents=True, exist_ok=True)
  with open(run / ".train.lock", "w") as f:
    try:
      fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      print(f"waiting for another process that trains {run}", flush=True)
      fcntl.flock(f, fcntl.LOCK_EX)
    yield  # closing the file releases the lock


def _timed(run: pathlib.Path, steps: int, train) -> None:
  """Runs `train` (to step `steps`) and adds its wall time, the load and the steps it covered to
  run/train_seconds.json. A run resumed from a checkpoint adds its part; a part that was stopped
  before it finished is not there (it left no record), which `train_seconds` accounts for."""
  start, load, first = time.time(), os.getloadavg()[0], priors.newest_step(run)
  train()
  path = run / "train_seconds.json"
  old = json.loads(path.read_text()) if path.exists() else {"seconds": 0.0, "parts": []}
  took = time.time() - start
  old["seconds"] = round(old["seconds"] + took, 1)
  old["parts"].append({"seconds": round(took, 1), "load": round(load, 2), "steps": [first, steps]})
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


# ---------------------------------------------------------------------------------------------
# Cells, in the order they run: seed by seed (a stopped study has every arm of its first seeds),
# the main task's arms, the other tasks', then the data-scaling cells not already among them.


def cells(study: StudyConfig):
  """(task, demos, variant, seed) of every fine-tune + evaluation the study runs, in order; the
  arms of another action head than the diffusion head (their own pre-training) come last."""
  out = []
  for s in study.seeds:
    for t in study.eval_tasks:
      out += [(t, d, v, s) for d in study.demos for v in study.variants_for(t)]
  if study.scaling_task:
    out += [
      (study.scaling_task, d, v, s)
      for s in study.seeds
      for d in study.scaling_demos
      for v in study.scaling_variants
    ]
  out = list(dict.fromkeys(out))
  return sorted(out, key=lambda c: VARIANTS[c[2]].head != "diffusion")  # stable


def perturbed(study: StudyConfig, task: str, demos: int) -> tuple[str, ...]:
  """The perturbations a cell is also evaluated under: the main task at the first demo count."""
  main = study.eval_tasks and task == study.eval_tasks[0] and demos == study.demos[0]
  return study.perturbations if main else ()


# ---------------------------------------------------------------------------------------------
# The trials file.


def trials_path(study: StudyConfig) -> pathlib.Path:
  return study.results / "trials.jsonl"


def read_trials(path: pathlib.Path) -> list[dict]:
  if not path.exists():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def cell_key(row: dict) -> tuple:
  """What identifies one evaluation: every trial of it shares this."""
  return (
    row["stage"],
    row["task"],
    row["demos"],
    row["variant"],
    row["seed"],
    row["perturbation"],
    row["train_steps"],
  )


def trial_rows(study: StudyConfig, key: tuple, res, layout_base: int, extra: dict) -> list[dict]:
  """One dict per rollout: study, stage, task, camera, demos, variant, mode, seed, trial,
  layout seed, the noise seed of its first query (None: drawn by the server), success, steps,
  perturbation (None in-domain), the checkpoint's step, and the cell's timing (`extra`)."""
  from controlvla_jax.sim import evaluate

  stage, task, demos, variant, seed, perturbation, train_steps = key
  v = VARIANTS.get(variant)
  base = {
    "study": study.name,
    "stage": stage,
    "task": task,
    "camera": study.camera,
    "demos": demos,
    "variant": variant,
    "mode": v.mode if v else "pretrain",
    "pretrained": v.pretrained if v else None,
    "seed": seed,
    "perturbation": perturbation,
    "train_steps": train_steps,
  }
  return [
    {
      **base,
      "trial": i,
      "layout_seed": evaluate.layout_seed(seed, i, layout_base),
      "noise_seed": t.noise_seed,
      "success": t.success,
      "steps": t.steps,
      **extra,
    }
    for i, t in enumerate(res.trials)
  ]


def _append(path: pathlib.Path, rows: list[dict]) -> None:
  """Appends a cell's lines in one write to an O_APPEND file, so the shards' cells never
  interleave."""
  path.parent.mkdir(parents=True, exist_ok=True)
  fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
  try:
    os.write(fd, "".join(json.dumps(r) + "\n" for r in rows).encode())
  finally:
    os.close(fd)


def evaluate_run(
  study: StudyConfig,
  key: tuple,
  run: pathlib.Path,
  trials: int,
  layout_base: int,
  videos: pathlib.Path | None = None,
  step: int | None = None,
  progress: bool = False,
):
  """`trials` rollouts of `run` (its EMA weights at `step`, the last by default) as the
  evaluation `key` runs them: its task, seed and perturbation, the study's camera, rollout cap and
  workers, layouts from `layout_base` on; returns `evaluate.evaluate`'s result."""
  from controlvla_jax.sim import evaluate

  _, task, _, _, seed, perturbation, _ = key
  return evaluate.evaluate(
    str(run),
    task,
    trials,
    camera=study.camera,
    seed=seed,
    max_steps=max_steps(study, task),
    video_dir=videos and str(videos),
    num_videos=study.num_videos,
    layout_base=layout_base,
    perturbation=perturbation,
    step=step,
    progress=progress,
    workers=study.eval_workers,
  )


def _evaluate(
  study: StudyConfig, done: set, key: tuple, run, trials: int, layout_base: int, extra=None, **how
) -> None:
  """`evaluate_run` (`how`: its videos and step) unless the evaluation `key` is done; appends its
  trial lines (with `extra`'s fields)."""
  if key in done:
    return
  stage, task, demos, variant, seed, perturbation, _ = key
  start = time.time()
  res = evaluate_run(study, key, run, trials, layout_base, **how)
  took = time.time() - start
  extra = {
    **(extra or {}),
    "data": task_data(study, task),
    "train_s": train_seconds(run),
    "eval_s_per_trial": round(took / max(trials, 1), 2),
    "load": round(os.getloadavg()[0], 2),
  }
  _append(trials_path(study), trial_rows(study, key, res, layout_base, extra))
  done.add(key)
  where = f" ({perturbation})" if perturbation else ""
  print(
    f"{stage} {task} {demos} demos {variant} seed {seed} step {key[-1]}{where}: "
    f"{res.successes}/{len(res.trials)} ({took / max(trials, 1):.1f} s/trial)",
    flush=True,
  )


# ---------------------------------------------------------------------------------------------
# The stages.


def pilot_run(study: StudyConfig, task: str, seed: int) -> pathlib.Path:
  name = f"{_slug(task)}_{study.pilot_demos}_{BASELINE}_s{seed}"
  return pathlib.Path(study.out_dir) / "runs" / "pilot" / name


def pilot_config(study: StudyConfig, task: str, seed: int):
  """The baseline exactly as a study cell trains it, for the pilot's longest budget, with a
  checkpoint at each of the pilot's budgets."""
  steps = max(study.pilot_steps)
  cfg, run = finetune_config(
    study, task, study.pilot_demos, BASELINE, seed, steps, pilot_run(study, task, seed)
  )
  every = math.gcd(*study.pilot_steps)
  train = dataclasses.replace(cfg.train, checkpoint_every=every, keep_checkpoints=steps // every)
  return dataclasses.replace(cfg, train=train), run


def run_pilot(study: StudyConfig, done: set, shard: tuple[int, int] = (0, 1)) -> None:
  from controlvla_jax.sim import sweep

  runs = [(t, s) for t in study.pilot_tasks for s in study.pilot_seeds]
  for task, seed in runs[shard[0] :: shard[1]]:
    keys = [("pilot", task, study.pilot_demos, BASELINE, seed, None, s) for s in study.pilot_steps]
    if all(key in done for key in keys):
      continue
    cfg, run = pilot_config(study, task, seed)
    _train_cell(cfg, BASELINE, None)
    for key in sorted(keys, key=lambda key: key[-1]):
      layouts = sweep.VALIDATION_LAYOUTS
      _evaluate(study, done, key, run, study.pilot_trials, layouts, step=key[-1])


def run_prior_check(study: StudyConfig, done: set, pretrained: pathlib.Path) -> None:
  """The pre-trained policy on some of its own training tasks (held-out layouts of them): if it
  solves none, pre-training is not a variable of the study."""
  from controlvla_jax.sim import evaluate

  for task in study.prior_tasks:
    key = ("prior", task, study.pretrain_episodes, "pretrained", 0, None, study.pretrain_steps)
    base = evaluate.EVAL_SEED_OFFSET
    extra = {"prior": priors.fingerprint(pretrained)}
    _evaluate(study, done, key, pretrained, study.prior_trials, base, extra=extra)


def run(
  study: StudyConfig,
  shard: tuple[int, int] = (0, 1),
  deadline: float | None = None,
  only: tuple[str, ...] = (),
) -> pathlib.Path:
  """Runs (or resumes) the whole study, or shard k of n of it; returns the path of its RESULTS.md.
  With a `deadline` (a time.time()), the shard takes only cells that fit before it; with `only`
  (glob patterns over "task/demos/variant/seed"), only the cells that match one (`queue`).

  Shards are processes that share the study (`controlvla study --shard k/n`; a training process
  leaves part of a CPU host idle, and each GPU can take one): shard 0 collects the data,
  pre-trains the diffusion head and checks the prior, shard 1 % n pre-trains another head;
  pilot runs are dealt round-robin. The cells are one queue (`queue`): each shard takes the
  first cell in `cells` order that is neither done nor held by another, so the shards finish
  together and seeds finish in order; a shard that stops releases its cell to the others.
  """
  from controlvla_jax.data import rlds
  from controlvla_jax.sim import report

  check(study)
  select(study, only)  # a pattern that matches no cell is an error before any work
  k = shard[0]
  # TensorFlow must be loaded before MuJoCo opens a rendering context in this process (Mesa's
  # and TF's LLVM copies clash the other way round); training loads it, evaluation renders.
  rlds.import_tf()
  out = pathlib.Path(study.out_dir)
  out.mkdir(parents=True, exist_ok=True)
  study.results.mkdir(parents=True, exist_ok=True)
  t0 = time.time()
  if k == 0:
    (study.results / "study.json").write_text(json.dumps(dataclasses.asdict(study), indent=1))
    collect_data(study)
    check_data(study)
  else:
    _wait(lambda: _collected(study), "shard 0's datasets")
  done = {cell_key(r) for r in read_trials(trials_path(study))}
  if study.pilot_tasks:
    run_pilot(study, done, shard)
    report.write(study, time.time() - t0)
  if k == 0:
    run_prior_check(study, done, pretrain(study, "diffusion"))
  if not study.eval_tasks:  # the pilot decides them (and B): its curve is in the report
    print("\nno eval_tasks yet: choose them and B from the pilot, then run again")
    return report.write(study, time.time() - t0)
  for cell, done in queue(study, shard, deadline=deadline, only=only):
    run_cell(study, done, cell)
  return report.write(study, time.time() - t0)


def queue(
  study: StudyConfig,
  shard: tuple[int, int] = (0, 1),
  every_s: float = 60.0,
  deadline: float | None = None,
  only: tuple[str, ...] = (),
):
  """(cell, the evaluations done) for each cell this shard takes, until every cell is done (or,
  with a `deadline`, a time.time(), until no cell left fits before it; with `only`, glob
  patterns, every cell that `select` keeps).

  A cell is taken by holding `claim`'s lock while the caller runs it (until the next item is
  asked for): the first cell in `cells` order that is not done, that no other process holds, and
  whose pre-training is there or is this shard's to do (`pretrain_owner`). While every cell left
  is held elsewhere, it waits: a cell whose holder stops is taken over (it resumes from its
  checkpoint), so no cell is left behind. A deadline skips the cells whose estimated time left
  (`status`) does not fit before it: a process with a wall-clock limit, whose disk does not
  outlive it, starts only cells it can finish. A cell without an estimate yet always fits."""
  k, n = shard
  chosen = select(study, only)
  while True:
    done = {cell_key(r) for r in read_trials(trials_path(study))}
    left = [c for c in chosen if not cell_done(study, c, done)]
    if deadline is not None:
      need = {c["cell"]: c["seconds_left"] for c in status(study)}
      fits = [c for c in left if need.get(c) is None or time.time() + need[c] <= deadline]
      if left and not fits:
        print(f"shard {k}: none of the {len(left)} cells left fits before the deadline", flush=True)
      left = fits
    if not left:
      return
    for cell in left:
      head = VARIANTS[cell[2]].head
      if VARIANTS[cell[2]].pretrained and pretrain_owner(head, n) != k:
        if not prior_ready(study, head):
          continue  # another shard's pre-training is not there yet
      with claim(study, cell, k) as mine:
        if not mine:
          continue
        # Re-read under the lock: another shard may have finished it since.
        done = {cell_key(r) for r in read_trials(trials_path(study))}
        yield cell, done
        break
    else:
      time.sleep(every_s)  # the cells left are held elsewhere (or wait for a pre-training)


def cell_name(cell: tuple) -> str:
  """A cell as `--only` and `--rerun` spell it: task/demos/variant/seed."""
  return "/".join(str(x) for x in cell)


def select(study: StudyConfig, only: tuple[str, ...] = (), flag: str = "--only") -> list[tuple]:
  """The cells, in `cells` order, whose `cell_name` matches one of the glob patterns `only` (all
  of them without any), e.g. "*/*/controlvla_flow/*": a shard that runs some arms first. A
  pattern that matches no cell is an error that lists the cells."""
  from controlvla_jax.errors import UserError

  every = cells(study)
  if not only:
    return every
  unmatched = [p for p in only if not any(fnmatch.fnmatchcase(cell_name(c), p) for c in every)]
  if unmatched:
    names = "\n  ".join(cell_name(c) for c in every)
    raise UserError(
      f"{flag} {' '.join(unmatched)} matches none of the study's cells",
      f"give glob patterns over task/demos/variant/seed, e.g. '*/*/controlvla_flow/*'; the "
      f"cells are:\n  {names}",
    )
  return [c for c in every if any(fnmatch.fnmatchcase(cell_name(c), p) for p in only)]


def claim_path(study: StudyConfig, cell: tuple) -> pathlib.Path:
  return pathlib.Path(study.out_dir) / "claims" / f"{cell_run(study, *cell).name}.lock"


@contextlib.contextmanager
def claim(study: StudyConfig, cell: tuple, shard: int):
  """Yields True while this process holds the cell's flock (out_dir/claims/<run>.lock; the
  system releases it when the process ends, however it ends), False when another holds it. The
  file records the holder (shard, host, pid) for `status`."""
  path = claim_path(study, cell)
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "a+") as f:
    try:
      fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      yield False
      return
    try:
      f.seek(0)
      f.truncate()
      f.write(json.dumps({"shard": shard, "host": socket.gethostname(), "pid": os.getpid()}))
      f.flush()
      yield True
    finally:
      f.seek(0)
      f.truncate()  # released: nobody holds it


def holder(study: StudyConfig, cell: tuple) -> int | None:
  """The shard that holds `cell` now, from its claim file (a holder on another host is taken at
  its word; one on this host must be a live process), or None."""
  try:
    info = json.loads(claim_path(study, cell).read_text() or "null")
  except (OSError, ValueError):
    return None
  if not isinstance(info, dict):
    return None
  if info.get("host") == socket.gethostname():
    try:
      os.kill(int(info["pid"]), 0)
    except ProcessLookupError:
      return None  # it stopped without a word (killed)
    except PermissionError:
      pass
  return info.get("shard")


def cell_keys(study: StudyConfig, cell: tuple) -> list[tuple]:
  """The evaluations of one cell (in-domain, then each perturbation, then its curve's steps), as
  `cell_key`s."""
  task, demos, variant, seed = cell
  return [
    ("main", task, demos, variant, seed, p, budget(study, variant))
    for p in (None, *perturbed(study, task, demos))
  ] + [("curve", task, demos, variant, seed, None, s) for s in curve_steps(study, cell)]


def cell_done(study: StudyConfig, cell: tuple, done: set) -> bool:
  """Whether every evaluation of `cell` is among `done` (`cell_key`s of the trials file)."""
  return all(key in done for key in cell_keys(study, cell))


def status(study: StudyConfig, only: tuple[str, ...] = ()) -> list[dict]:
  """Where every cell (of those `select`ed by `only`) stands, in `cells` order, for `controlvla
  study --status`: the shard that holds it now (`holder`; None), its state ("done";
  "evaluating": trained, evaluations missing; "training": a checkpoint short of the budget;
  "pending"), its newest checkpoint, the evaluations done, and an estimate of the seconds it
  still needs from the cells already measured (None until one has been): the median training
  time of finished cells of the same variant and demo count (of any, scaled by the budget,
  where there is none), scaled by the steps left, plus the median evaluation time per trial on
  its task times the trials left."""
  every = read_trials(trials_path(study))
  done = {cell_key(r) for r in every}
  rows = [r for r in every if r["stage"] == "main"]
  train_s = {}  # (variant, demos) -> seconds of each finished cell
  for r in {cell_key(r): r for r in rows if r["perturbation"] is None}.values():
    if r.get("train_s"):
      train_s.setdefault((r["variant"], r["demos"]), []).append(r["train_s"] / r["train_steps"])
  per_step_any = [x for v in train_s.values() for x in v]
  trial_s = {}
  for r in {cell_key(r): r for r in rows}.values():
    if r.get("eval_s_per_trial"):
      trial_s.setdefault(r["task"], []).append(r["eval_s_per_trial"])
  trial_any = [x for v in trial_s.values() for x in v]

  def median(xs):
    return sorted(xs)[len(xs) // 2] if xs else None

  out = []
  for cell in select(study, only):
    task, demos, variant, seed = cell
    keys = cell_keys(study, cell)
    evals = sum(k in done for k in keys)
    steps = budget(study, variant)
    step = priors.newest_step(cell_run(study, *cell))
    if evals == len(keys):
      state = "done"
    else:
      state = "evaluating" if step >= steps else "training" if step else "pending"
    per_step = median(train_s.get((variant, demos), per_step_any))
    per_trial = median(trial_s.get(task, trial_any))
    left = None
    if per_step is not None and per_trial is not None:
      left = max(steps - step, 0) * per_step + (len(keys) - evals) * study.trials * per_trial
    out.append(
      {
        "cell": cell,
        "held_by": None if state == "done" else holder(study, cell),
        "state": state,
        "step": min(step, steps),
        "budget": steps,
        "evaluations": f"{evals}/{len(keys)}",
        "seconds_left": None if state == "done" else left,
      }
    )
  return out


def describe_status(study: StudyConfig, shards: int = 1, only: tuple[str, ...] = ()) -> str:
  """`status` as a table of the unfinished cells (of those `only` selects), the work left and the
  wall time it takes `shards` processes that share the queue."""
  cells_ = status(study, only)
  lines = [
    "| held by | task | demos | variant | seed | state | step | evaluations | left, min |",
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for c in cells_:
    if c["state"] == "done":
      continue
    task, demos, variant, seed = c["cell"]
    left = "-" if c["seconds_left"] is None else f"{c['seconds_left'] / 60:.0f}"
    held = "-" if c["held_by"] is None else f"shard {c['held_by']}"
    lines.append(
      f"| {held} | {task} | {demos} | {variant} | {seed} | {c['state']} "
      f"| {c['step']}/{c['budget']} | {c['evaluations']} | {left} |"
    )
  mine = [c for c in cells_ if c["state"] != "done"]
  finished_ = len(cells_) - len(mine)
  which = f" matching {' '.join(only)}" if only else ""
  lines += ["", f"{finished_} of {len(cells_)} cells{which} done, {len(mine)} left."]
  known = [c["seconds_left"] for c in mine if c["seconds_left"] is not None]
  if known:
    # The shards share one queue: the work divides, but no faster than its longest cell.
    wall = max(sum(known) / shards, max(known))
    unknown = len(mine) - len(known)
    extra = f" ({unknown} cells without an estimate yet)" if unknown else ""
    lines.append(
      f"about {sum(known) / 3600:.1f} h of work left{extra}: about {wall / 3600:.1f} h on "
      f"{shards} shard{'s' if shards > 1 else ''}"
    )
  lines.append(
    "(estimates: medians of the finished cells' training and evaluation times, at the loads "
    "they ran under)"
  )
  return "\n".join(lines)


def pretrain_owner(head: str, n: int) -> int:
  """The shard that pre-trains `head` of n shards: shard 0 the diffusion head, shard 1 % n any
  other; the rest wait for it (`exclusive` guards a run against a second trainer anyway)."""
  return 0 if head == "diffusion" else 1 % n


def run_cell(study: StudyConfig, done: set, cell: tuple) -> None:
  """Fine-tunes one cell (pre-training its head first where it is missing) and evaluates it,
  in-domain and under its perturbations, unless its trials are already there."""
  from controlvla_jax.sim import evaluate

  task, demos, variant, seed = cell
  if cell_done(study, cell, done):
    return
  keys = cell_keys(study, cell)
  pre = pretrain(study, VARIANTS[variant].head) if VARIANTS[variant].pretrained else None
  run_dir = finetune(study, pre, task, demos, variant, seed)
  prior = {"prior": priors.fingerprint(pre) if pre else None}
  for key in keys:
    base = evaluate.EVAL_SEED_OFFSET
    if key[0] == "curve":  # an earlier checkpoint of the run, on the same layouts
      _evaluate(study, done, key, run_dir, study.trials, base, extra=prior, step=key[-1])
      continue
    first = seed == study.seeds[0] and key[5] is None
    videos = study.results / "videos" / f"{_slug(task)}_{demos}_{variant}" if first else None
    _evaluate(study, done, key, run_dir, study.trials, base, extra=prior, videos=videos)


def _collected(study: StudyConfig) -> bool:
  data = pathlib.Path(study.out_dir) / "data"
  names = ["pretrain", *(f"fewshot_{_slug(t)}" for t in _fewshot_tasks(study))]
  return all((data / f"{name}.collection.json").exists() for name in names)


def _wait(ready, what: str, every_s: float = 30.0) -> None:
  if not ready():
    print(f"waiting for {what}", flush=True)
  while not ready():
    time.sleep(every_s)


def check(study: StudyConfig) -> None:
  """The config's mistakes, before anything runs."""
  from controlvla_jax.errors import UserError

  names = [*study.variants, *study.secondary_variants, *study.scaling_variants]
  if unknown := sorted(set(names) - set(VARIANTS)):
    raise UserError(f"unknown variants {unknown}", f"choose from {', '.join(VARIANTS)}")
  if study.pilot_tasks and not study.pilot_steps:
    raise UserError("pilot_tasks without pilot_steps", "give the budgets the pilot evaluates")
  if study.perturbations:
    from controlvla_jax.sim import perturb

    if bad := sorted(set(study.perturbations) - set(perturb.PERTURBATIONS)):
      raise UserError(f"unknown perturbations {bad}", f"choose from {perturb.PERTURBATIONS}")


def budget(study: StudyConfig, variant: str) -> int:
  """The training steps of `variant`'s cells: B, plus the pre-training's for the compute-matched
  arm."""
  return study.finetune_steps + (study.pretrain_steps if VARIANTS[variant].extra_steps else 0)


def _fewshot_tasks(study: StudyConfig) -> list[str]:
  scaling = [study.scaling_task] if study.scaling_task else []
  return list(dict.fromkeys([*study.eval_tasks, *scaling, *study.pilot_tasks]))


def _slug(task: str) -> str:
  return task.replace("-v3", "").replace("-", "_")


def finished(run: pathlib.Path, steps: int) -> bool:
  """A run is done when its newest checkpoint is at its last step."""
  return priors.newest_step(run) >= steps
