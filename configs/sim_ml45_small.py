"""The comparison at the scale that fits a 2-core CPU in about an hour (what RESULTS.md reports):
12 ML45 training tasks x 8 demos for pre-training, one held-out ML45 test task (door-unlock) with
10 demos for every variant, 2 training seeds x 10 held-out trials per cell, and the data-scaling
curve (10/20/50 demos) for ControlVLA and the from-scratch baseline.

Launch (every stage resumes):
  controlvla study --config sim_ml45_small
  controlvla study --config sim_ml45_small --set camera=corner3 out_dir=runs/ml45_small_corner3
"""

from controlvla_jax.studies.study_config import StudyConfig

PRETRAIN_TASKS = (
  "button-press-v3",
  "coffee-button-v3",
  "door-close-v3",
  "door-open-v3",
  "drawer-close-v3",
  "drawer-open-v3",
  "faucet-open-v3",
  "handle-press-v3",
  "lever-pull-v3",
  "pick-place-v3",
  "push-v3",
  "window-open-v3",
)


def get_config() -> StudyConfig:
  return StudyConfig(
    out_dir="runs/ml45_small_wrist",
    pretrain_tasks=PRETRAIN_TASKS,
    pretrain_episodes=8,
    eval_tasks=("door-unlock-v3",),
    demos=(10,),
    seeds=(0, 1),
    trials=10,
    scaling_task="door-unlock-v3",
    scaling_demos=(10, 20, 50),
    pretrain_steps=3000,
    finetune_steps=500,
    batch_size=32,
    eval_max_steps=120,
  )
