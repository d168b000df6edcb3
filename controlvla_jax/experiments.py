"""Shared builders of named experiments (the files in configs/ call these).

The paper's eight real-world fine-tuning tasks (arXiv 2506.16211, Table 1): instruction, kind and
demonstration count as the table gives them; the objects are the ones the instruction names, in
that order (the mask order: object k's masks are mask k of every frame). The released recipe
(runs/controlvla_pnptoy.sh, kvcontrol_fintune_diffusion_transformer_umi_workspace.yaml): the
pre-trained policy fine-tuned in full, lr 1e-4 (object encoder and ViT 3e-5), AdamW
(0.95, 0.999), weight decay 1e-6, cosine with 1000 warm-up steps, no gradient clipping, 801
epochs at an effective batch of 64 (32 x 2 accumulation), EMA power 0.75.
"""

from __future__ import annotations

import dataclasses
import math

from controlvla_jax import config as c
from controlvla_jax.models import config as mc

PAPER_MEAN_SUCCESS_RATE = 0.767  # ControlVLA over the six short tasks, 20 trials each
PAPER_LONG_HORIZON_SUCCESS = (0.567, 0.633)  # the two long-horizon tasks' overall rates
EPOCHS = 801  # the released fine-tuning budget: passes over every window of the demos
BATCH_SIZE = 64
# The released fine-tuning demos (UMI-style, GoPro video) are recorded at ~60 Hz (59.94) and the
# policy runs at 20 Hz (obs_down_sample_steps 3); DROID is recorded at 15 Hz and pre-trained at
# 7.5 Hz (stride 2).
FINETUNE_SOURCE_HZ, FINETUNE_TARGET_HZ = 60.0, 20.0
DROID_SOURCE_HZ, DROID_TARGET_HZ = 15.0, 7.5
# A run's windows are counted in its data when it starts (data/budget.py: one per recorded step).
# For a budget shown before the demos exist, the paper gives no episode lengths: ~20 s is assumed,
# ~1,200 windows per demo at 60 Hz.
ASSUMED_DEMO_SECONDS = 20.0


def sim_data(data: c.DataConfig) -> c.DataConfig:
  """The simulation policy's input (configs/sim.py, sim_finetune.py): no augmentation (at 64 px
  from the wrist camera, with 10 demos and a 10-minute budget, the released crop, rotation and
  colour jitter cost it most of its success), min-max action statistics per chunk position (the
  released single range over the chunk cost it centimetres on the next actions), the demos held
  in memory (data/memory.py). docs/sim_policy.md measures both."""
  return dataclasses.replace(data, augment=False, in_memory=True, action_stats="per_step")


@dataclasses.dataclass(frozen=True)
class PaperTask:
  name: str  # the config is finetune_<name>
  title: str  # the paper's name of the task
  kind: str  # Table 1's category
  instruction: str  # Table 1's instruction, verbatim
  demos: int  # Table 1's demonstrations
  objects: tuple[str, ...]  # what the instruction names, in mask order
  success_rate: float | None = None  # ControlVLA's published success rate, where one is published
  success_note: str = ""  # what the rate measures

  @property
  def assumed_windows(self) -> int:
    """Windows of the paper's demos at the assumed length (one per recorded step at 60 Hz)."""
    return round(self.demos * ASSUMED_DEMO_SECONDS * FINETUNE_SOURCE_HZ)

  @property
  def estimated_steps(self) -> int:
    """The released budget at the assumed demo length: 801 epochs x windows / batch 64 (a run
    counts its own demos' windows instead: train.epochs)."""
    return math.ceil(EPOCHS * self.assumed_windows / BATCH_SIZE)


PAPER_TASKS = {
  t.name: t
  for t in (
    PaperTask(
      "rearrange_cup",
      "RearrangeCup",
      "rigid pick & place",
      "Rearrange the cup and set it on the light plate.",
      14,
      ("cup", "light plate"),
    ),
    PaperTask(
      "organize_toy",
      "OrganizeToy",
      "soft pick & place",
      "Pick up the green toy and place it in the blue bowl.",
      20,
      ("green toy", "blue bowl"),
      0.80,
      "the data-scaling study at 20 demos, 25 trials",
    ),
    PaperTask(
      "organize_scissors",
      "OrganizeScissors",
      "precise pick & place",
      "Pick up the scissors from the pen holder into the blue basket.",
      15,
      ("scissors", "pen holder", "blue basket"),
    ),
    PaperTask(
      "open_cabinet",
      "OpenCabinet",
      "articulated",
      "Open the cabinet with the black handle.",
      11,
      ("cabinet", "black handle"),
    ),
    PaperTask(
      "fold_clothes",
      "FoldClothes",
      "deformable",
      "Fold up the sleeves of the pink clothing on the table.",
      16,
      ("sleeves", "pink clothing"),
    ),
    PaperTask(
      "pour_cubes",
      "PourCubes",
      "pouring",
      "Pour the blocks from the green cup into the blue box.",
      19,
      ("blocks", "green cup", "blue box"),
    ),
    PaperTask(
      "organize_multi_objs",
      "OrganizeMultiObjs",
      "long horizon (3 stages)",
      "Organize eggplant, strawberry, and carrot into the woven basket.",
      25,
      ("eggplant", "strawberry", "carrot", "woven basket"),
    ),
    PaperTask(
      "replace_obj_in_drawer",
      "ReplaceObjInDrawer",
      "long horizon (3 stages)",
      "Open the drawer, take out the bread, and put the carrot in.",
      25,
      ("drawer", "bread", "carrot"),
    ),
  )
}


def paper_task(config_name: str) -> PaperTask | None:
  """The paper task behind a config name (finetune_<task>), or None."""
  return PAPER_TASKS.get(config_name.removeprefix("finetune_"))


# The released data recipe, shared by both phases: commanded targets, the min-max normalizer
# without clipping, the relative proprio keys with the start pose + N(0, 0.05) noise.
RELEASED_DATA = dict(
  action_space="relative_10d",
  action_target="commanded",
  normalization="minmax",
  proprio="relative",
  start_pose_noise=0.05,
)
# The released fine-tuning: ~60 Hz demos run at 20 Hz (stride 3), the rotation w.r.t. the
# episode's start, repeat-frame augmentation before the grasp (runs/controlvla_pnptoy.sh: 0.5).
RELEASED_FINETUNE_DATA = dict(
  RELEASED_DATA,
  source_rate_hz=FINETUNE_SOURCE_HZ,
  target_rate_hz=FINETUNE_TARGET_HZ,
  start_pose="episode",
  repeat_frame_prob=0.5,
)
# The released DROID pre-training: 15 Hz at 7.5 Hz (stride 2), the rotation w.r.t. the window's
# first frame, no repeat-frame augmentation (droid_pretrain.yaml: 0.0), and each 180x320 frame's
# columns 0-89 dropped before a cubic resize to 224 (droid_dataset.py).
RELEASED_PRETRAIN_DATA = dict(
  RELEASED_DATA,
  source_rate_hz=DROID_SOURCE_HZ,
  target_rate_hz=DROID_TARGET_HZ,
  start_pose="window",
  repeat_frame_prob=0.0,
  image_crop_left=90 / 320,
  resize_interpolation="cubic",
)


def paper_finetune(name: str) -> c.ExperimentConfig:
  """Full fine-tuning (the paper's recipe) of the DROID pre-trained paper policy on the task's
  demos at data/<name>/<name>_demos, with one mask per named object."""
  task = PAPER_TASKS[name]
  return c.ExperimentConfig(
    model=mc.paper(
      object_branch=True, objects=mc.ObjectEncoderConfig(num_objects=len(task.objects))
    ),
    data=c.DataConfig(
      datasets=(c.DatasetSpec(name=f"{name}_demos", data_dir=f"data/{name}"),),
      batch_size=BATCH_SIZE,
      **RELEASED_FINETUNE_DATA,
    ),
    optim=c.OptimizerConfig(lr=1e-4, vision_lr=3e-5, warmup_steps=1000, grad_clip=0.0),
    finetune=c.FinetuneConfig(mode="full"),
    train=c.TrainConfig(
      epochs=EPOCHS,  # steps from the demos' windows when the run starts (data/budget.py)
      policy_weights="raw",  # the released code deploys its raw model
      steps=task.estimated_steps,
      log_every=50,
      checkpoint_every=5000,
      keep_checkpoints=3,
      workdir=f"runs/finetune_{name}",
    ),
    task=task.instruction,
    object_names=task.objects,
  )
