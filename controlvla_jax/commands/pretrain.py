"""`controlvla pretrain --config NAME [--data-dir D --dataset NAME ...] [--set k=v ...]`:
pre-train a policy, or resume it from its run directory.

A rerun with the same --workdir resumes from the newest checkpoint that restores ("resumed from
step N"); a damaged one is moved to <workdir>/broken_checkpoints/. A resume may change train.*
and data.* keys (e.g. more train.steps), not the model: that is refused, by key, before any file
is touched.

  controlvla pretrain --config tiny --data-dir data --dataset my_demos --workdir runs/my_pretrain
"""

from controlvla_jax.commands import train


def add_arguments(parser):
  train.add_common(parser)


def run(args):
  return train.run_phase(args, "pretrain")
