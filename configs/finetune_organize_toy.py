"""The paper's OrganizeToy (soft pick & place, 20 demos): "Pick up the green toy and place it in
the blue bowl."

Objects, in mask order: green toy, blue bowl. Full fine-tuning of the DROID pre-trained paper
policy with the released budget (801 epochs at batch 64: 75094 steps at ~300 windows a demo).
Paper success rate: 80% (the data-scaling study at 20 demos, 25 trials).

Launch:
  controlvla masks --data-dir data/organize_toy --dataset organize_toy_raw \
      --objects "green toy,blue bowl" --out organize_toy_demos
  controlvla finetune --config finetune_organize_toy --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("organize_toy")
