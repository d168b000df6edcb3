"""`controlvla sweep --config NAME`: one-factor arms of a from-scratch policy on one task, trained
and evaluated on validation layouts (studies/sweep.py); resumes per cell."""

from __future__ import annotations

import argparse

from controlvla_jax.commands import data_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--config", required=True, help="a sweep in configs/ (e.g. sim_diagnosis)")
  data_args.add_overrides(parser, "task=hand-insert-v3 out_dir=runs/x")
  parser.add_argument(
    "--arms",
    nargs="*",
    default=[],
    metavar="NAME",
    help="run only these arms (default: all, in the sweep's order); the table lists every arm",
  )


def run(args: argparse.Namespace) -> int:
  from controlvla_jax import config as config_lib
  from controlvla_jax.errors import UserError
  from controlvla_jax.studies import sweep

  cfg = config_lib.override(config_lib.load(args.config), args.set)
  names = [a.name for a in cfg.arms]
  if unknown := [n for n in args.arms if n not in names]:
    raise UserError(
      f"{args.config} has no arm {', '.join(unknown)}", f"its arms: {', '.join(names)}"
    )
  path = sweep.run(cfg, tuple(args.arms))
  print(f"\nwrote {path}")
  return 0
