"""Tiny few-shot fine-tune on CPU: object branch on top of `tiny`, from a handful of demos with masks.

Trains the object branch only (`finetune.mode=branch`, the cheap gradient-masked mode; the
paper's recipe is `--set finetune.mode=full`), with gradient clipping at 1 as the CPU studies ran.

Launch:
  controlvla finetune --config tiny_finetune --pretrained runs/tiny_pretrain \
      --set train.workdir=runs/tiny_finetune
"""

from controlvla_jax import config as c
from controlvla_jax.models import config as mc


def get_config() -> c.ExperimentConfig:
  return c.ExperimentConfig(
    model=mc.tiny(object_branch=True),
    data=c.DataConfig(
      datasets=(c.DatasetSpec(name="metaworld_fewshot", data_dir="runs/demo/data"),),
      batch_size=16,
      shuffle_buffer=2000,
    ),
    optim=c.OptimizerConfig(lr=3e-4, vision_lr=3e-4, warmup_steps=30, grad_clip=1.0),
    finetune=c.FinetuneConfig(mode="branch"),
    train=c.TrainConfig(
      steps=200,
      log_every=10,
      checkpoint_every=100,
      keep_checkpoints=2,
      workdir="runs/tiny_finetune",
    ),
  )
