"""Few-shot fine-tuning of the simulation policy with the object branch, the paper's recipe (`full`
mode): `tiny_finetune`'s settings with `mc.sim()`. The demo and the study fine-tune with it.

Launch:
  controlvla finetune --config sim_finetune --pretrained runs/sim_pretrain \
      --set train.workdir=runs/sim_finetune
"""

import dataclasses

from controlvla_jax import config as c, experiments
from controlvla_jax.models import config as mc


def get_config() -> c.ExperimentConfig:
  base = c.get("tiny_finetune")
  return dataclasses.replace(
    base,
    model=mc.sim(object_branch=True),
    data=experiments.sim_data(base.data),
    finetune=dataclasses.replace(base.finetune, mode="full"),
    train=dataclasses.replace(base.train, workdir="runs/sim_finetune"),
  )
