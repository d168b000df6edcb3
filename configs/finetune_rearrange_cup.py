"""The paper's RearrangeCup (rigid pick & place, 14 demos): "Rearrange the cup and set it on the
light plate."

Objects, in mask order: cup, light plate. Full fine-tuning of the DROID pre-trained paper policy
with the released budget (801 epochs at batch 64: 52566 steps at ~300 windows a demo). Paper
success rate: not published per task (the six short tasks' mean: 76.7%).

Launch:
  controlvla masks --data-dir data/rearrange_cup --dataset rearrange_cup_raw \
      --objects "cup,light plate" --out rearrange_cup_demos
  controlvla finetune --config finetune_rearrange_cup --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("rearrange_cup")
