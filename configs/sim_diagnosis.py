"""What makes a from-scratch policy learn bin-picking from 10 wrist-camera demos at 64 px: each arm
changes one thing of `tiny` (the previous simulation policy), trained from scratch on the same
demos and evaluated on the same 20 validation layouts (docs/sim_policy.md holds the table).

Launch (resumes per cell):
  controlvla sweep --config sim_diagnosis
"""

import dataclasses

from controlvla_jax.sim.sweep import Arm, SweepConfig


def _vision(**kw):
  return lambda cfg: dataclasses.replace(
      cfg, model=cfg.model.replace(vision=dataclasses.replace(cfg.model.vision, **kw)))


def _denoiser(**kw):
  return lambda cfg: dataclasses.replace(
      cfg, model=cfg.model.replace(denoiser=dataclasses.replace(cfg.model.denoiser, **kw)))


def _data(**kw):
  return lambda cfg: dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **kw))


def _optim(**kw):
  return lambda cfg: dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, **kw))


def _then(*fns):
  def apply(cfg):
    for fn in fns:
      cfg = fn(cfg)
    return cfg
  return apply


CONV = _vision(kind="conv", width=64)

ARMS = (
    Arm("tiny", "nothing: ViT 16 px patches (4 x 4 grid), 64 wide, 2 blocks; denoiser 64 x 2"),
    Arm("conv", "conv encoder: 8 x 8 grid of tokens (models/conv_vision.py)", CONV),
    Arm("vit_p8", "ViT with 8 px patches (8 x 8 grid)", _vision(patch_size=8)),
    Arm("conv_wide", "conv encoder + denoiser 128 wide, 4 layers",
        _then(CONV, _vision(kind="conv", width=128), _denoiser(width=128, depth=4, num_heads=4))),
    Arm("conv_count4", "conv encoder, 4 actions per chunk executed (not 8)", count=4,
        trained_as="conv"),
    Arm("conv_count16", "conv encoder, the whole chunk executed (16)", count=16, trained_as="conv"),
    Arm("conv_lr1e-4", "conv encoder, lr 1e-4 (not 3e-4)", _then(CONV, _optim(lr=1e-4, vision_lr=1e-4))),
    Arm("conv_quantile", "conv encoder, quantile normalization with clipping (the old one)",
        _then(CONV, _data(normalization="quantile"))),
    Arm("conv_observed", "conv encoder, observed next poses as targets (the old ones)",
        _then(CONV, _data(action_target="observed"))),
    Arm("conv_noaug", "conv encoder, no augmentation", _then(CONV, _data(augment=False))),
    Arm("conv_relative", "conv encoder, the released proprio (relative to the current frame)",
        _then(CONV, _data(proprio="relative"),
              lambda cfg: dataclasses.replace(cfg, model=cfg.model.replace(
                  proprio_dim=16, proprio_keys=(3, 6, 6, 1))))),
)


def get_config() -> SweepConfig:
  return SweepConfig(out_dir="runs/sim_diagnosis", base="tiny", task="bin-picking-v3", arms=ARMS,
                     demos=10, seeds=(0,), trials=20, steps=3000, batch_size=32, max_steps=350)
