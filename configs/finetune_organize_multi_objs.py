"""The paper's OrganizeMultiObjs (long horizon (3 stages), 25 demos): "Organize eggplant,
strawberry, and carrot into the woven basket."

Objects, in mask order: eggplant, strawberry, carrot, woven basket. Full fine-tuning of the
DROID pre-trained paper policy with the released budget (801 epochs at batch 64: 93868 steps at
~300 windows a demo). Paper success rate: not published per task (the two long-horizon tasks:
56.7% and 63.3% overall).

Launch:
  controlvla masks --data-dir data/organize_multi_objs --dataset organize_multi_objs_raw \
      --objects "eggplant,strawberry,carrot,woven basket" --out organize_multi_objs_demos
  controlvla finetune --config finetune_organize_multi_objs --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("organize_multi_objs")
