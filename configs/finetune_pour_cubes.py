"""The paper's PourCubes (pouring, 19 demos): "Pour the blocks from the green cup into the blue
box."

Objects, in mask order: blocks, green cup, blue box. Full fine-tuning of the DROID pre-trained
paper policy with the released budget (801 epochs at batch 64: 71340 steps at ~300 windows a
demo). Paper success rate: not published per task (the six short tasks' mean: 76.7%).

Launch:
  controlvla masks --data-dir data/pour_cubes --dataset pour_cubes_raw \
      --objects "blocks,green cup,blue box" --out pour_cubes_demos
  controlvla finetune --config finetune_pour_cubes --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("pour_cubes")
