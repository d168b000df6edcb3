"""`controlvla sweep --config NAME`: one-factor arms of a from-scratch policy on one task, trained
and evaluated on validation layouts (sim/sweep.py); resumes per cell."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--config", required=True, help="a sweep in configs/ (e.g. sim_diagnosis)")
  parser.add_argument(
    "--set",
    nargs="*",
    default=[],
    metavar="KEY=VALUE",
    help="typed overrides of the sweep, e.g. task=hand-insert-v3 out_dir=runs/x",
  )


def run(args: argparse.Namespace) -> int:
  from controlvla_jax import config as config_lib
  from controlvla_jax.sim import sweep

  path = sweep.run(config_lib.override(config_lib.load(args.config), args.set))
  print(f"\nwrote {path}")
  return 0
