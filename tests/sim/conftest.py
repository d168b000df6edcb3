"""Simulation tests share one small pick-place environment per module.

TensorFlow is imported here, at collection time, before anything renders: Mesa's software GL and
TensorFlow carry separate LLVM copies, and a process that renders first and imports TensorFlow
afterwards crashes (see `sim/camera.py`). The other order is safe.
"""

from __future__ import annotations

import pytest

from controlvla_jax.data import rlds

rlds.import_tf()


@pytest.fixture(scope="module")
def env():
  from controlvla_jax.sim import env as env_lib

  with env_lib.MetaWorldEnv("pick-place-v3", image_size=48, seed=0) as e:
    yield e


def _tiny_run(workdir, fake_batches, *overrides):
  """A one-step tiny run (real orbax checkpoint, identity statistics) in `workdir`, one layer in
  each transformer: what is traced to train and to serve it is half the tiny policy's."""
  from controlvla_jax import config as config_lib
  from controlvla_jax.serving.policy import identity_norm_stats
  from controlvla_jax.training import trainer

  cfg = config_lib.get(
    "tiny",
    [
      f"train.workdir={workdir}",
      "train.steps=1",
      "data.batch_size=2",
      "train.checkpoint_every=1",
      "optim.warmup_steps=0",
      "model.vision.depth=1",
      "model.denoiser.depth=1",
      *overrides,
    ],
  )
  trainer.train(
    cfg, "pretrain", batches=fake_batches(cfg), stats=identity_norm_stats(cfg.model), progress=False
  )
  return workdir


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory, fake_batches):
  """A one-step tiny run to serve and evaluate."""
  return _tiny_run(tmp_path_factory.mktemp("run"), fake_batches)


@pytest.fixture(scope="session")
def rtc_run_dir(tmp_path_factory, fake_batches):
  """The same, trained with training-time real-time chunking (train.rtc_max_delay=4)."""
  return _tiny_run(tmp_path_factory.mktemp("rtc_run"), fake_batches, "train.rtc_max_delay=4")
