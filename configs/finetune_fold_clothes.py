"""The paper's FoldClothes (deformable, 16 demos): "Fold up the sleeves of the pink clothing on the
table."

Objects, in mask order: sleeves, pink clothing. Full fine-tuning of the DROID pre-trained paper
policy with the released budget (801 epochs at batch 64: 60075 steps at ~300 windows a demo).
Paper success rate: not published per task (the six short tasks' mean: 76.7%).

Launch:
  controlvla masks --data-dir data/fold_clothes --dataset fold_clothes_raw \
      --objects "sleeves,pink clothing" --out fold_clothes_demos
  controlvla finetune --config finetune_fold_clothes --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("fold_clothes")
