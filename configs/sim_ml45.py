"""The paper's comparison and ablations in Meta-World ML45: pre-train on the 45 training tasks,
fine-tune on the 5 held-out test tasks from 10 and 20 demos, 2 seeds x 50 trials per cell, plus
the data-scaling curve on one task. Wrist camera (the paper's setup); `--set camera=corner3`
(and a separate out_dir) for the third-person camera.

Launch (hours on CPU; every stage resumes):
  controlvla study --config sim_ml45
  controlvla study --config sim_ml45 --set camera=corner3 out_dir=runs/ml45_corner3
"""

from controlvla_jax.sim import tasks
from controlvla_jax.sim.study import StudyConfig


def get_config() -> StudyConfig:
  return StudyConfig(
    out_dir="runs/ml45_wrist",
    pretrain_tasks=tasks.ML45_TRAIN,
    pretrain_episodes=20,
    eval_tasks=tasks.ML45_TEST,
    demos=(10, 20),
    seeds=(0, 1),
    trials=50,
    scaling_task="bin-picking-v3",
    scaling_demos=(10, 20, 50),
    pretrain_steps=20_000,
    finetune_steps=3000,
    batch_size=32,
    eval_max_steps=300,
  )
