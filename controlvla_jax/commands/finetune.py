"""`controlvla finetune --config NAME --pretrained RUN_DIR`: few-shot fine-tune with the object
branch.

The model is the pre-trained run's (its config.json), with the fine-tune config's object branch
(model.object_branch, model.zero_init_control, model.objects) added; any other model key comes
from --pretrained, so a pre-training made with model overrides needs none repeated here. A
`--set model.KEY=...` that changes the pre-trained tensors is refused, by key. What trains is
finetune.mode.

  controlvla finetune --config tiny_finetune --pretrained runs/my_pretrain \\
      --data-dir data --dataset my_demos_masks --workdir runs/my_finetune \\
      --set task="put the cube in the bowl" object_names="['cube', 'bowl']"
"""

from controlvla_jax.commands import train


def add_arguments(parser):
  train.add_common(parser)
  parser.add_argument(
    "--pretrained",
    help="run directory of the pre-training (config.json, "
    "norm_stats.json, checkpoints/); omit with --set finetune.use_pretrained=False",
  )


def run(args):
  return train.run_phase(args, "finetune", pretrained=args.pretrained)
