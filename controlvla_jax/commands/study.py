"""`controlvla study --config NAME`: the simulation comparison (collect, pre-train, fine-tune every
variant, evaluate, report); `controlvla demo` is the same on the built-in toy config."""

from __future__ import annotations

import argparse
import logging
import time

from controlvla_jax.commands import data_args
from controlvla_jax.errors import UserError


def add_arguments(parser: argparse.ArgumentParser, default: str | None = None) -> None:
  parser.add_argument(
    "--config",
    default=default,
    required=default is None,
    help="a study in configs/ (sim_demo, sim_study, ...)",
  )
  data_args.add_overrides(parser, "trials=20 seeds=[0] out_dir=runs/x")
  parser.add_argument(
    "--shard",
    default="0/1",
    metavar="K/N",
    help="run shard K of N: N processes share the study (shard 0 collects and pre-trains; "
    "each takes the next cell nobody holds)",
  )
  parser.add_argument(
    "--status",
    action="store_true",
    help="only print where each cell stands, which shard holds it, and the time left "
    "(with --shard K/N: on N shards; with --only: of the cells it selects)",
  )
  parser.add_argument(
    "--hours",
    type=float,
    default=None,
    help="a wall-clock limit: take only cells whose estimated time left (--status) fits in "
    "what is left of HOURS from now, and stop when none does (for machines whose disk does "
    "not outlive the job)",
  )
  parser.add_argument(
    "--only",
    nargs="+",
    default=(),
    metavar="PATTERN",
    help="take only the cells whose task/demos/variant/seed matches one of these glob "
    "patterns, e.g. '*/*/controlvla_flow/*' (the others stay for shards without --only)",
  )
  parser.add_argument(
    "--rerun",
    nargs="+",
    metavar="TASK/DEMOS/ARM/SEED",
    help="train done cells again beside the study's runs (from the kept prior, collecting the "
    "data where it is missing), evaluate them in-domain on the same layouts and noise, and "
    "compare every trial with the committed one; glob patterns rerun several cells, e.g. "
    "'bin-picking-v3/10/*/*' a whole table",
  )
  parser.add_argument(
    "--retrain",
    action="store_true",
    help="with --rerun: delete an earlier rerun of the cell and train it from the start "
    "(without: an earlier rerun is resumed, a finished one only evaluated again)",
  )
  parser.add_argument(
    "--report",
    action="store_true",
    help="only regenerate the report (the figures, then RESULTS.md) from the study's results",
  )


def run(args: argparse.Namespace) -> int:
  logging.basicConfig(level=logging.WARNING)
  # Imported where the command runs (`controlvla --help` imports every command).
  from controlvla_jax import config as config_lib
  from controlvla_jax.studies import status

  cfg = config_lib.override(config_lib.load(args.config), args.set)
  from controlvla_jax.studies.decisive.schema import DecisiveConfig

  if isinstance(cfg, DecisiveConfig):
    return _decisive(cfg, args)
  if getattr(args, "status", False):
    shards = parse_shard(getattr(args, "shard", "0/1"))[1]
    print(status.describe_status(cfg, shards, tuple(getattr(args, "only", ()))))
    return 0
  if getattr(args, "rerun", None):
    return _rerun(cfg, tuple(args.rerun), getattr(args, "retrain", False))
  wall_s = None
  if not getattr(args, "report", False):
    # The runner trains and renders: imported only where the study runs.
    from controlvla_jax.studies import runner

    hours = getattr(args, "hours", None)
    if hours is not None and hours <= 0:
      raise UserError(f"--hours {hours}", "give the hours the shard may run, e.g. --hours 2.5")
    deadline = time.time() + 3600 * hours if hours is not None else None
    shard = parse_shard(getattr(args, "shard", "0/1"))
    wall_s = runner.run(cfg, shard, deadline, tuple(getattr(args, "only", ())))
  print(f"\nwrote {write_report(cfg, wall_s)}")
  return 0


def write_report(cfg, wall_s: float | None = None):
  """The report's steps over the results: keep the loss curves of the runs that are here, draw
  the figures, write the Markdown. -> the path of RESULTS.md"""
  # Imported where the command runs (`controlvla --help` imports every command).
  from controlvla_jax.studies import losses, plots, report, trials

  losses.keep_all(cfg)
  plots.write(cfg, trials.read_trials(cfg))
  return report.write(cfg, wall_s)


def _decisive(cfg, args: argparse.Namespace) -> int:
  """The decisive study's status, run and report (studies/decisive/): the same flags."""
  from controlvla_jax.studies.decisive import report, status

  only = tuple(getattr(args, "only", ()))
  shard = parse_shard(getattr(args, "shard", "0/1"))
  if getattr(args, "status", False):
    print(status.describe_status(cfg, shard[1], only))
    return 0
  if getattr(args, "rerun", None):
    raise UserError("--rerun is the old study's", "the decisive study reruns a cell with --only")
  if not getattr(args, "report", False):
    from controlvla_jax.studies.decisive import flow  # trains and renders

    hours = getattr(args, "hours", None)
    deadline = time.time() + 3600 * hours if hours else None
    flow.run(cfg, shard, deadline, only)
  print(f"\nwrote {report.write_all(cfg)}")
  return 0


def _rerun(cfg, patterns: tuple[str, ...], retrain: bool) -> int:
  from controlvla_jax.studies import rerun  # trains and renders (see `run`)

  differ = 0
  for cell in rerun.select_done(cfg, patterns):
    result = rerun.rerun(cfg, cell, retrain)
    print(rerun.describe(result), flush=True)
    differ += bool(result["exact"] and result["differ"])
  return 1 if differ else 0


def parse_shard(text: str) -> tuple[int, int]:
  try:
    k, n = (int(x) for x in text.split("/"))
  except ValueError:
    raise UserError(f"--shard {text!r}", "give K/N, e.g. 1/2") from None
  if not 0 <= k < n:
    raise UserError(f"--shard {text!r}: K must be in 0..N-1", "e.g. --shard 0/2 and --shard 1/2")
  return k, n
