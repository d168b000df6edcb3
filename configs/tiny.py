"""Tiny pre-training run on CPU: the tests' and the built-in demo's model, on a DROID-schema dataset.

Launch (after `controlvla collect ... --name metaworld_pretrain --out-dir runs/demo/data`):
  controlvla pretrain --config tiny --set train.workdir=runs/tiny_pretrain
"""

from controlvla_jax import config as c
from controlvla_jax.models import config as mc


def get_config() -> c.ExperimentConfig:
  return c.ExperimentConfig(
    model=mc.tiny(),
    data=c.DataConfig(
      datasets=(c.DatasetSpec(name="metaworld_pretrain", data_dir="runs/demo/data"),),
      batch_size=16,
      shuffle_buffer=2000,
    ),
    optim=c.OptimizerConfig(lr=3e-4, vision_lr=3e-4, warmup_steps=50, grad_clip=1.0),
    train=c.TrainConfig(
      steps=300,
      log_every=10,
      checkpoint_every=100,
      keep_checkpoints=2,
      workdir="runs/tiny_pretrain",
    ),
  )
