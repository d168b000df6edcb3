"""The paper's eight real-world fine-tuning tasks (Table 1), one experiment per task: full
fine-tuning (the paper's recipe) of the DROID pre-trained paper policy, with the released data
recipe and budget (controlvla_jax/experiments.py): 801 epochs over the demos' windows at batch 64,
the steps counted from the demos when the run starts (`controlvla info` shows how), the demos'
~60 Hz run at 20 Hz.

Select a task by name, `finetune_<task>` or `finetune:<task>`; the task is the argument of
get_config. Objects are the masks' channels, in the order the instruction names them.

Launch (OrganizeToy; every task alike, with its own objects):
  controlvla masks --data-dir data/organize_toy --dataset organize_toy_raw \
      --objects "green toy,blue bowl" --out organize_toy_demos
  controlvla finetune --config finetune_organize_toy --pretrained runs/pretrain_droid

  task                   demos  objects (mask order)
  rearrange_cup          14     cup, light plate
  organize_toy           20     green toy, blue bowl (paper: 80% at 20 demos)
  organize_scissors      15     scissors, pen holder, blue basket
  open_cabinet           11     cabinet, black handle
  fold_clothes           16     sleeves, pink clothing
  pour_cubes             19     blocks, green cup, blue box
  organize_multi_objs    25     eggplant, strawberry, carrot, woven basket
  replace_obj_in_drawer  25     drawer, bread, carrot
"""

from controlvla_jax import experiments

# The experiments of this file: get_config's arguments, the paper tasks' names (the config
# loader reads this tuple).
ARGS = tuple(experiments.PAPER_TASKS)


def get_config(task: str):
  return experiments.paper_finetune(task)
