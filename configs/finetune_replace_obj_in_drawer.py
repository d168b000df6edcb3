"""The paper's ReplaceObjInDrawer (long horizon (3 stages), 25 demos): "Open the drawer, take out
the bread, and put the carrot in."

Objects, in mask order: drawer, bread, carrot. Full fine-tuning of the DROID pre-trained paper
policy with the released budget (801 epochs at batch 64: 93868 steps at ~300 windows a demo).
Paper success rate: not published per task (the two long-horizon tasks: 56.7% and 63.3%
overall).

Launch:
  controlvla masks --data-dir data/replace_obj_in_drawer --dataset replace_obj_in_drawer_raw \
      --objects "drawer,bread,carrot" --out replace_obj_in_drawer_demos
  controlvla finetune --config finetune_replace_obj_in_drawer --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("replace_obj_in_drawer")
