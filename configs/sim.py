"""Pre-training of the simulation policy (`mc.sim()`: conv encoder, 128-wide denoiser) on a
DROID-schema dataset of Meta-World demos: `tiny`'s recipe with the policy that learns and its
learning rate, 1e-3 for every parameter (the diagnosis, docs/sim_policy.md). The demo and the study
pre-train with it.

Launch (after `controlvla collect ... --name metaworld_pretrain --out-dir runs/demo/data`):
  controlvla pretrain --config sim --set train.workdir=runs/sim_pretrain
"""

import dataclasses

from controlvla_jax import config as c, experiments
from controlvla_jax.models import config as mc


def get_config() -> c.ExperimentConfig:
  base = c.get("tiny")
  return dataclasses.replace(
    base,
    model=mc.sim(),
    data=experiments.sim_data(base.data),
    optim=dataclasses.replace(base.optim, lr=1e-3, vision_lr=1e-3),
    train=dataclasses.replace(base.train, workdir="runs/sim_pretrain"),
  )
