"""The decisive study's runs, built on the study's own (studies/runs.py): each prior's
pre-training on its corpus and camera (kept with the results, studies/priors.py), and each
fine-tuning run at its (lr, norm, jitter): a constant lr after the warm-up, a checkpoint kept
every `keep_every` steps, the full frame (`crop_scale`), colour jitter alone where it is on."""

from __future__ import annotations

import dataclasses
import pathlib

from controlvla_jax import config as config_lib
from controlvla_jax.studies import priors, runs
from controlvla_jax.studies.decisive import corpora
from controlvla_jax.studies.decisive.decisions import Run
from controlvla_jax.studies.decisive.plan import run_name
from controlvla_jax.studies.decisive.schema import DecisiveConfig, Prior, pretrain_steps_for


def prior_of(study: DecisiveConfig, name: str) -> Prior:
  return next(p for p in study.priors if p.name == name)


def prior_config(study: DecisiveConfig, prior: Prior):
  """The prior's pre-training: the study's pre-training experiment on its corpus and camera."""
  view = dataclasses.replace(study, camera=prior.camera)
  run = pathlib.Path(study.out_dir) / "runs" / "priors" / prior.name
  base = config_lib.get(study.pretrain_config)
  steps = pretrain_steps_for(study, prior)
  cfg = runs.on_data(base, view, corpora.corpus_name(prior), "train", prior.seed, run, steps)
  return config_lib.validate(
    dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, crop_scale=study.crop_scale))
  )


def pretrain(study: DecisiveConfig, prior: Prior) -> pathlib.Path:
  """The prior's policy: kept with the results, or pre-trained (resumed) here and kept."""
  cfg = prior_config(study, prior)
  if kept := priors.find(study.results, prior.name, cfg):
    return kept
  run = pathlib.Path(cfg.train.workdir)
  runs.train(cfg, "pretrain")
  extra = {"train_s": runs.train_seconds(run), "episodes": prior.size, "tasks": list(prior.tasks)}
  return priors.publish(study.results, prior.name, run, extra)


def prior_ready(study: DecisiveConfig, name: str) -> pathlib.Path | None:
  """The kept prior's folder, None before it is kept."""
  kept = priors.kept_dir(study.results, name)
  return kept if (kept / priors.RECORD).exists() else None


def run_dir(study: DecisiveConfig, run: Run) -> pathlib.Path:
  return pathlib.Path(study.out_dir) / "runs" / run_name(run)


def finetune_config(study: DecisiveConfig, run: Run):
  """One fine-tuning run of the study (the module doc)."""
  view = dataclasses.replace(study, camera=run.camera, finetune_lr=run.lr, scratch_lr=run.lr)
  cfg, path = runs.finetune_config(
    view, run.task, run.demos, run.variant, run.seed, study.run_steps, run_dir(study, run)
  )
  name = corpora.fewshot_name(study, run.task, run.camera)
  spec = config_lib.DatasetSpec(name, str(corpora.data_dir(study)), split=f"train[:{run.demos}]")
  data = dataclasses.replace(
    cfg.data,
    datasets=(spec,),
    crop_scale=study.crop_scale,
    augment=run.jitter,
    rotation_deg=0.0,
    color_jitter=study.jitter,
  )
  cfg = dataclasses.replace(
    cfg,
    data=data,
    optim=dataclasses.replace(cfg.optim, schedule="constant", warmup_steps=study.warmup_steps),
    train=dataclasses.replace(
      cfg.train, checkpoint_every=study.keep_every, keep_period=study.keep_every
    ),
    finetune=dataclasses.replace(cfg.finetune, reuse_norm_stats=run.norm == "prior"),
  )
  return config_lib.validate(cfg), path


def train(study: DecisiveConfig, run: Run) -> pathlib.Path:
  """Trains (or resumes) one run to its last step; returns its folder."""
  cfg, path = finetune_config(study, run)
  pre = prior_ready(study, run.prior) if run.prior else None
  if run.prior and pre is None:
    raise RuntimeError(f"{run_name(run)}: its prior {run.prior} is not kept yet")
  runs.train_cell(cfg, run.variant, pre)
  return path
