"""The paper's comparison in simulation: pre-train on many tasks, fine-tune each variant on few
demos of held-out tasks, evaluate closed loop, and report.

Every stage writes its outputs under `out_dir` and is skipped when they already exist, so a study
that was stopped resumes where it was: datasets, the pre-training run (one per action head the
arms use: `runs/pretrain`, and `runs/pretrain_flow` for the flow arms), each fine-tuning run
(`runs/<task>_<demos>_<variant>_s<seed>`) and each evaluation (a line of `results.jsonl`).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

from controlvla_jax import config as config_lib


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


@dataclasses.dataclass(frozen=True)
class StudyConfig:
  out_dir: str = "runs/study"  # everything the study makes
  pretrain_config: str = "sim"  # experiment of the pre-training run
  finetune_config: str = "sim_finetune"  # experiment every fine-tuning run starts from
  pretrain_tasks: tuple[str, ...] = ()  # the pre-training corpus' tasks
  pretrain_episodes: int = 20  # demos per pre-training task
  eval_tasks: tuple[str, ...] = ()  # held-out tasks: few-shot demos, fine-tuning, evaluation
  demos: tuple[int, ...] = (10, 20)  # few-shot set sizes (nested: the 10 are the first of the 20)
  variants: tuple[str, ...] = DEFAULT_VARIANTS
  seeds: tuple[int, ...] = (0, 1)  # training seeds per cell
  trials: int = 50  # evaluation rollouts per cell, on held-out layouts
  scaling_task: str = ""  # the data-scaling curve's task ("" = none)
  scaling_demos: tuple[int, ...] = (10, 20, 50)
  scaling_variants: tuple[str, ...] = ("controlvla", "dp_scratch")
  camera: str = "gripperPOV"  # the policy camera (wrist); e.g. "corner2" for third-person
  image_size: int = 64  # frames and masks, pixels
  pretrain_steps: int = 2000
  finetune_steps: int = 1000  # B: every arm's budget (the compute-matched arm adds pretrain_steps)
  batch_size: int = 32
  eval_max_steps: int = 200  # rollout length limit
  workers: int = 2  # collection processes
  collect_seed: int = 0  # layout seeds of the demos (evaluation uses disjoint ones)
  num_videos: int = 2  # rollout videos per cell (first seed only)


def image_key(camera: str) -> str:
  return "wrist_image_left" if camera == "gripperPOV" else "exterior_image_1_left"


def collect_data(study: StudyConfig) -> None:
  from controlvla_jax.sim import collect

  data = pathlib.Path(study.out_dir) / "data"
  settings = collect.Settings(
    camera=study.camera, image_size=study.image_size, max_steps=max(study.eval_max_steps, 200)
  )
  sets = [("pretrain", study.pretrain_tasks, study.pretrain_episodes)]
  most = max((*study.demos, *(study.scaling_demos if study.scaling_task else ())), default=0)
  sets += [(f"fewshot_{_slug(t)}", (t,), most) for t in _fewshot_tasks(study)]
  for name, tasks, episodes in sets:
    if tasks and not (data / f"{name}.collection.json").exists():
      collect.collect(
        tasks, episodes, study.collect_seed, str(data), name, settings, workers=study.workers
      )


def pretrain(study: StudyConfig, head: str = "diffusion"):
  from controlvla_jax.training import trainer

  run = pretrain_dir(study, head)
  cfg = _on_data(
    config_lib.get(study.pretrain_config), study, "pretrain", "train", 0, run, study.pretrain_steps
  )
  cfg = dataclasses.replace(cfg, model=cfg.model.replace(head=head))
  if not finished(run, cfg.train.steps):
    trainer.train(cfg, "pretrain")
  return run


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


def finetune_config(study: StudyConfig, task: str, demos: int, variant: str, seed: int):
  from controlvla_jax.sim import tasks as task_lib

  v = VARIANTS[variant]
  run = pathlib.Path(study.out_dir) / "runs" / f"{_slug(task)}_{demos}_{variant}_s{seed}"
  steps = study.finetune_steps + (study.pretrain_steps if v.extra_steps else 0)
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
  cfg = dataclasses.replace(
    cfg,
    model=cfg.model.replace(
      object_branch=v.branch, zero_init_control=v.zero_init, objects=objects, head=v.head
    ),
    finetune=dataclasses.replace(cfg.finetune, mode=v.mode, use_pretrained=v.pretrained),
    task=spec.instruction,
    object_names=tuple(spec.objects),
  )
  return config_lib.validate(cfg), run


def finetune(
  study: StudyConfig, pretrained: pathlib.Path, task: str, demos: int, variant: str, seed: int
) -> pathlib.Path:
  from controlvla_jax.training import trainer

  cfg, run = finetune_config(study, task, demos, variant, seed)
  if not finished(run, cfg.train.steps):
    # Pre-trained variants keep the pre-training's norm statistics (their actions are learned in
    # that scale); from-scratch variants compute the few-shot data's own.
    trainer.train(
      cfg, "finetune", pretrained=str(pretrained) if VARIANTS[variant].pretrained else None
    )
  return run


def cells(study: StudyConfig):
  """(task, demos, variant, seed) of every fine-tune + evaluation the study runs, in order."""
  out = [
    (t, d, v, s)
    for t in study.eval_tasks
    for d in study.demos
    for v in study.variants
    for s in study.seeds
  ]
  if study.scaling_task:
    out += [
      (study.scaling_task, d, v, s)
      for d in study.scaling_demos
      for v in study.scaling_variants
      for s in study.seeds
    ]
  return list(dict.fromkeys(out))


def run(study: StudyConfig) -> pathlib.Path:
  """Runs (or resumes) the whole study; returns the path of RESULTS.md."""
  from controlvla_jax.data import rlds
  from controlvla_jax.sim import evaluate, report

  # TensorFlow must be loaded before MuJoCo opens a rendering context in this process (Mesa's
  # and TF's LLVM copies clash the other way round); training loads it, evaluation renders.
  rlds.import_tf()
  out = pathlib.Path(study.out_dir)
  out.mkdir(parents=True, exist_ok=True)
  (out / "study.json").write_text(json.dumps(dataclasses.asdict(study), indent=1))
  t0 = time.time()
  collect_data(study)
  heads = dict.fromkeys(["diffusion", *(VARIANTS[v].head for _, _, v, _ in cells(study))])
  pre = {head: pretrain(study, head) for head in heads}
  results = out / "results.jsonl"
  done = {tuple(r["cell"]) for r in report.read(results)}
  for task, demos, variant, seed in cells(study):
    if (task, demos, variant, seed) in done:
      continue
    run_dir = finetune(study, pre[VARIANTS[variant].head], task, demos, variant, seed)
    videos = out / "videos" / f"{_slug(task)}_{demos}_{variant}" if seed == study.seeds[0] else None
    res = evaluate.evaluate(
      str(run_dir),
      task,
      study.trials,
      camera=study.camera,
      seed=seed,
      max_steps=study.eval_max_steps,
      video_dir=videos and str(videos),
      num_videos=study.num_videos,
    )
    report.append(results, (task, demos, variant, seed), res)
    print(f"{task} {demos} demos {variant} seed {seed}: {res.successes}/{len(res.trials)}")
  return report.write(study, results, out, wall_s=time.time() - t0)


def _fewshot_tasks(study: StudyConfig) -> list[str]:
  return list(
    dict.fromkeys([*study.eval_tasks, *([study.scaling_task] if study.scaling_task else [])])
  )


def _slug(task: str) -> str:
  return task.replace("-v3", "").replace("-", "_")


def finished(run: pathlib.Path, steps: int) -> bool:
  """A run is done when its newest checkpoint is at its last step."""
  ckpts = run / "checkpoints"
  return ckpts.exists() and any(p.name == str(steps) for p in ckpts.iterdir())
