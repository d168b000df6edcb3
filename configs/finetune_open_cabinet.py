"""The paper's OpenCabinet (articulated, 11 demos): "Open the cabinet with the black handle."

Objects, in mask order: cabinet, black handle. Full fine-tuning of the DROID pre-trained paper
policy with the released budget (801 epochs at batch 64: 41302 steps at ~300 windows a demo).
Paper success rate: not published per task (the six short tasks' mean: 76.7%).

Launch:
  controlvla masks --data-dir data/open_cabinet --dataset open_cabinet_raw \
      --objects "cabinet,black handle" --out open_cabinet_demos
  controlvla finetune --config finetune_open_cabinet --pretrained runs/pretrain_droid
"""

from controlvla_jax import experiments


def get_config():
  return experiments.paper_finetune("open_cabinet")
