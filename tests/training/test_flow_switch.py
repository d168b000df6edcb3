"""model.head as a config switch: set from the command line, carried by a fine-tune, and a
fine-tune that names another head than its pre-trained run's is refused (same tensors, other
meaning)."""

import dataclasses

import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.errors import UserError
from controlvla_jax.models import config as mc
from controlvla_jax.training import preflight


def test_the_head_is_a_typed_override():
  base = config_lib.ExperimentConfig(model=mc.tiny())
  cfg = config_lib.override(base, ["model.head=flow", "model.flow.euler_steps=4"])
  assert (cfg.model.head, cfg.model.flow.euler_steps) == ("flow", 4)
  with pytest.raises(UserError, match="model.head"):
    config_lib.override(base, ["model.head=ddpm"])


def test_a_fine_tune_keeps_its_pretrained_head():
  flow = mc.tiny(head="flow")
  preflight.check_fits(flow, flow.with_object_branch(), "pre")  # the branch is what it adds
  with pytest.raises(UserError, match="model.head is 'flow' there, 'diffusion' here"):
    preflight.check_fits(flow, mc.tiny().with_object_branch(), "pre")


def test_a_fine_tune_keeps_its_pretrained_diffusion_target():
  sample = mc.sim()  # predicts x_0
  preflight.check_fits(sample, sample.with_object_branch(), "pre")
  epsilon = sample.replace(diffusion=dataclasses.replace(sample.diffusion, prediction="epsilon"))
  with pytest.raises(UserError, match="prediction"):
    preflight.check_fits(sample, epsilon.with_object_branch(), "pre")


def test_bad_flow_settings_are_refused():
  base = config_lib.ExperimentConfig(model=mc.tiny())
  for bad in ("model.flow.euler_steps=0", "model.flow.time_min=1.0", "model.flow.time_beta_a=0"):
    with pytest.raises(UserError, match="model.flow"):
      config_lib.override(base, [bad])
