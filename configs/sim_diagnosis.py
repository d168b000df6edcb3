"""What makes a from-scratch policy learn bin-picking from 10 wrist-camera demos at 64 px: each arm
changes one thing of `tiny` (the previous simulation policy), trained from scratch on the same
demos and evaluated on the same 20 validation layouts (docs/sim_policy.md holds the table).

Launch (resumes per cell):
  controlvla sweep --config sim_diagnosis
"""

import functools

from controlvla_jax.studies.sweep import Arm, SweepConfig, chain, edit

_vision = functools.partial(edit, "model.vision")
_denoiser = functools.partial(edit, "model.denoiser")
_diffusion = functools.partial(edit, "model.diffusion")
_data = functools.partial(edit, "data")
_optim = functools.partial(edit, "optim")
_train = functools.partial(edit, "train")
_then = chain


CONV = _vision(kind="conv", patch_size=4, width=64)
WIDE = _then(
  _vision(kind="conv", patch_size=4, width=128), _denoiser(width=128, depth=3, num_heads=4)
)

# conv_wide_sample_noaug: the arm the later ones change one thing of.
NOAUG = _then(WIDE, _diffusion(prediction="sample"), _data(augment=False, in_memory=True))
LR1E3 = _optim(lr=1e-3, vision_lr=1e-3)
# The released proprio: each frame's pose seen from the current frame (motion, not where the hand
# stands), its rotation from the episode's first pose, the gripper: one token per key.
RELATIVE = _then(
  _data(proprio="relative"),
  edit("model", proprio_dim=16, proprio_keys=(3, 6, 6, 1)),
)

# In the order they run: the likeliest fixes first (a sweep that is stopped has those).
ARMS = (
  Arm("tiny", "nothing: ViT 16 px patches (4 x 4 grid), 64 wide, 2 blocks; denoiser 64 x 2"),
  Arm("conv_wide", "conv encoder (8 x 8 grid) + denoiser 128 wide, 3 layers", WIDE),
  Arm(
    "conv_wide_sample",
    "conv_wide, the denoiser predicts x_0 (diffusion.prediction=sample)",
    _then(WIDE, _diffusion(prediction="sample")),
  ),
  Arm(
    "conv_wide_sample_noaug",
    "conv_wide_sample without augmentation, held in memory",
    NOAUG,
  ),
  Arm(
    "conv_wide_sample_noaug_count4",
    "conv_wide_sample_noaug, 4 actions per chunk executed",
    count=4,
    trained_as="conv_wide_sample_noaug",
  ),
  Arm(
    "conv_wide_sample_noaug_lr1e-3",
    "conv_wide_sample_noaug, lr 1e-3 (not 3e-4)",
    _then(NOAUG, LR1E3),
  ),
  Arm(
    "conv_wide_sample_noaug_lr1e-3_2500",
    "conv_wide_sample_noaug_lr1e-3, 2,500 steps (its cosine schedule; 3,000 take 11 min here)",
    _then(NOAUG, LR1E3, _train(steps=2500)),
  ),
  Arm(
    "lr1e-3_2500_count16",
    "conv_wide_sample_noaug_lr1e-3_2500, the whole chunk executed (16 actions, not 8)",
    count=16,
    trained_as="conv_wide_sample_noaug_lr1e-3_2500",
  ),
  Arm(
    "lr1e-3_2500_count12",
    "conv_wide_sample_noaug_lr1e-3_2500, 12 actions of each chunk executed (not 8)",
    count=12,
    trained_as="conv_wide_sample_noaug_lr1e-3_2500",
  ),
  Arm(
    "lr1e-3_2500_dropout0",
    "conv_wide_sample_noaug_lr1e-3_2500 without dropout in the denoiser (not 0.1)",
    _then(NOAUG, LR1E3, _train(steps=2500), _denoiser(dropout=0.0)),
  ),
  Arm(
    "lr2e-3_2500",
    "conv_wide_sample_noaug_lr1e-3_2500 at lr 2e-3 (not 1e-3)",
    _then(NOAUG, _optim(lr=2e-3, vision_lr=2e-3), _train(steps=2500)),
  ),
  Arm(
    "lr1e-3_2500_relative",
    "conv_wide_sample_noaug_lr1e-3_2500 with the released proprio (relative to the current frame)",
    _then(NOAUG, LR1E3, _train(steps=2500), RELATIVE),
  ),
  Arm(
    "lr1e-3_3000_relative",
    "lr1e-3_2500_relative at 3,000 steps (its cosine schedule)",
    _then(NOAUG, LR1E3, _train(steps=3000), RELATIVE),
  ),
  Arm(
    "lr1e-3_2500_keypoints32",
    "conv_wide_sample_noaug_lr1e-3_2500 with a token of 32 spatial-softmax keypoints per frame",
    _then(NOAUG, LR1E3, _train(steps=2500), _vision(keypoints=32)),
  ),
  Arm(
    "lr1e-3_2500_keypoints32_fine",
    "lr1e-3_2500_keypoints32, the keypoints read from the patchify's 16 x 16 map (not the 8 x 8)",
    _then(NOAUG, LR1E3, _train(steps=2500), _vision(keypoints=32, keypoint_level=0)),
  ),
  Arm(
    "lr1e-3_2500_repeat",
    "conv_wide_sample_noaug_lr1e-3_2500 with the released repeat-frame augmentation (p = 0.5: "
    "before the first grasp a window's history frames become its current one)",
    _then(NOAUG, LR1E3, _train(steps=2500), _data(repeat_frame_prob=0.5)),
  ),
  Arm(
    "lr1e-3_2500_obs1",
    "conv_wide_sample_noaug_lr1e-3_2500 with one observation frame (T_o = 1, not 2): no history "
    "to copy the motion from",
    _then(
      NOAUG,
      LR1E3,
      _train(steps=2500),
      edit("model", obs_horizon=1),
    ),
  ),
  Arm(
    "lr1e-3_2500_dropout0.25",
    "conv_wide_sample_noaug_lr1e-3_2500 with dropout 0.25 in the denoiser (not 0.1)",
    _then(NOAUG, LR1E3, _train(steps=2500), _denoiser(dropout=0.25)),
  ),
  Arm(
    "lr1e-3_2500_embdrop0.1",
    "conv_wide_sample_noaug_lr1e-3_2500 with dropout 0.1 on the denoiser's input and memory "
    "embeddings (not 0)",
    _then(NOAUG, LR1E3, _train(steps=2500), _denoiser(embedding_dropout=0.1)),
  ),
  Arm(
    "lr1e-3_2500_perstep",
    "conv_wide_sample_noaug_lr1e-3_2500 with action statistics per chunk position "
    "(data.action_stats='per_step', not one range pooled over the chunk)",
    _then(NOAUG, LR1E3, _train(steps=2500), _data(action_stats="per_step")),
  ),
  Arm(
    "lr1e-3_2500_vpred",
    "conv_wide_sample_noaug_lr1e-3_2500 predicting the velocity sqrt(a_t) eps - sqrt(1 - a_t) x_0 "
    "(diffusion.prediction='v_prediction', not x_0)",
    _then(NOAUG, LR1E3, _train(steps=2500), _diffusion(prediction="v_prediction")),
  ),
  Arm(
    "lr1e-3_2500_perstep_vpred",
    "lr1e-3_2500_perstep predicting the velocity (diffusion.prediction='v_prediction')",
    _then(
      NOAUG,
      LR1E3,
      _train(steps=2500),
      _data(action_stats="per_step"),
      _diffusion(prediction="v_prediction"),
    ),
  ),
  Arm(
    "conv_wide_budget",
    "conv_wide, 7,500 steps (its cosine schedule), evaluated every 1,500",
    _then(WIDE, _train(steps=7500)),
    curve=(1500, 3000, 4500, 6000),
  ),
  Arm("conv", "conv encoder: 8 x 8 grid of tokens (models/conv_vision.py), 64 wide", CONV),
  Arm(
    "conv_wide_count4",
    "conv_wide, 4 actions per chunk executed (not 8)",
    count=4,
    trained_as="conv_wide",
  ),
  Arm(
    "conv_wide_count16",
    "conv_wide, the whole chunk executed (16)",
    count=16,
    trained_as="conv_wide",
  ),
  Arm(
    "conv_wide_relative",
    "conv_wide, the released proprio (relative to the current frame)",
    _then(WIDE, RELATIVE),
  ),
  Arm(
    "conv_wide_observed",
    "conv_wide, observed next poses as targets (the old ones)",
    _then(WIDE, _data(action_target="observed")),
  ),
  Arm(
    "conv_wide_quantile",
    "conv_wide, quantile normalization with clipping (the old one)",
    _then(WIDE, _data(normalization="quantile")),
  ),
  Arm(
    "conv_wide_lr1e-4",
    "conv_wide, lr 1e-4 (not 3e-4)",
    _then(WIDE, _optim(lr=1e-4, vision_lr=1e-4)),
  ),
  Arm("vit_p8", "ViT with 8 px patches (8 x 8 grid)", _vision(patch_size=8)),
)


def get_config() -> SweepConfig:
  return SweepConfig(
    out_dir="runs/sim_diagnosis",
    base="tiny",
    task="bin-picking-v3",
    arms=ARMS,
    demos=10,
    seeds=(0,),
    trials=20,
    steps=3000,
    batch_size=32,
    max_steps=350,
  )
