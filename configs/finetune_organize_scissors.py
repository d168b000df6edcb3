"""The paper's OrganizeScissors (precise pick & place, 15 demos): "Pick up the scissors from the
pen holder into the blue basket."

Objects, in mask order: scissors, pen holder, blue basket. Full fine-tuning of the DROID pre-
trained paper policy with the released budget (801 epochs at batch 64: 56321 steps at ~300
windows a demo). Paper success rate: not published per task (the six short tasks' mean: 76.7%).

Launch:
  controlvla masks --data-dir data/organize_scissors --dataset organize_scissors_raw \
      --objects "scissors,pen holder,blue basket" --out organize_scissors_demos
  controlvla finetune --config finetune_organize_scissors --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("organize_scissors")
