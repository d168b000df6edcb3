"""`controlvla study --config NAME`: the simulation comparison (collect, pre-train, fine-tune every
variant, evaluate, report); `controlvla demo` is the same on the built-in toy config."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser, default: str | None = None) -> None:
  parser.add_argument(
    "--config",
    default=default,
    required=default is None,
    help="a study in configs/ (sim_demo, sim_ml45, ...)",
  )
  parser.add_argument(
    "--set",
    nargs="*",
    default=[],
    metavar="KEY=VALUE",
    help="overrides, e.g. trials=20 seeds=[0] out_dir=runs/x",
  )
  parser.add_argument(
    "--report",
    action="store_true",
    help="only regenerate the report (RESULTS.md, plots) from the study's trials file",
  )


def run(args: argparse.Namespace) -> int:
  import logging

  logging.basicConfig(level=logging.WARNING)
  from controlvla_jax import config as config_lib
  from controlvla_jax.sim import report, study

  cfg = config_lib.override(config_lib.load(args.config), args.set)
  path = report.write(cfg) if getattr(args, "report", False) else study.run(cfg)
  print(f"\nwrote {path}")
  return 0
