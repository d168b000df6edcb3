"""A resume may rename the model (a label) but not change its architecture."""

import dataclasses

import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.errors import UserError
from controlvla_jax.models import config as mc
from controlvla_jax.serving.policy import identity_norm_stats
from controlvla_jax.training import rundir


def test_a_renamed_model_resumes_and_another_architecture_does_not(tmp_path):
  cfg = config_lib.ExperimentConfig(model=mc.tiny())
  rundir.write_metadata(tmp_path, cfg, "pretrain", identity_norm_stats(cfg.model))
  renamed = dataclasses.replace(cfg, model=cfg.model.replace(name="sim"))
  assert rundir.check_resume(tmp_path, renamed, "pretrain") == ["model.name: 'tiny' -> 'sim'"]
  deeper = dataclasses.replace(
    cfg, model=cfg.model.replace(denoiser=dataclasses.replace(cfg.model.denoiser, depth=3))
  )
  with pytest.raises(UserError, match="model.denoiser.depth"):
    rundir.check_resume(tmp_path, deeper, "pretrain")
