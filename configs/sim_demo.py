"""The README's main job: the whole path at toy scale on CPU, in about half an hour.

Collects scripted demos of three Meta-World tasks (pre-training) and of one held-out task (10
few-shot demos with ground-truth masks), pre-trains the simulation policy, fine-tunes ControlVLA (in
full mode, the paper's recipe, and in the gradient-masked branch-only preset) and the from-scratch
Diffusion Policy baseline, evaluates them
closed loop through the policy server and the NumPy client, and writes the table, the plot and
rollout videos.

Launch:
  controlvla demo                      # = controlvla study --config sim_demo
"""

from controlvla_jax.studies.study_config import StudyConfig


def get_config() -> StudyConfig:
  return StudyConfig(
    out_dir="runs/demo",
    pretrain_tasks=("reach-v3", "button-press-v3", "drawer-open-v3"),
    pretrain_episodes=6,
    eval_tasks=("button-press-topdown-v3",),
    demos=(10,),
    variants=("controlvla", "branch_only", "dp_scratch"),
    seeds=(0,),
    trials=5,
    pretrain_steps=600,
    finetune_steps=300,
    batch_size=16,
    eval_max_steps=150,
    num_videos=1,
  )
