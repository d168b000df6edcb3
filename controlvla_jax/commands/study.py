"""`controlvla study --config NAME`: the simulation comparison (collect, pre-train, fine-tune every
variant, evaluate, report); `controlvla demo` is the same on the built-in toy config."""

from __future__ import annotations

import argparse
import time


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
    help="only regenerate the report (RESULTS.md, plots) from the study's trials file",
  )


def run(args: argparse.Namespace) -> int:
  import logging

  logging.basicConfig(level=logging.WARNING)
  from controlvla_jax import config as config_lib
  from controlvla_jax.sim import report, study

  cfg = config_lib.override(config_lib.load(args.config), args.set)
  if getattr(args, "status", False):
    shards = parse_shard(getattr(args, "shard", "0/1"))[1]
    print(study.describe_status(cfg, shards, tuple(getattr(args, "only", ()))))
    return 0
  if getattr(args, "rerun", None):
    from controlvla_jax.sim import rerun

    differ = 0
    for cell in rerun.select_done(cfg, tuple(args.rerun)):
      result = rerun.rerun(cfg, cell, getattr(args, "retrain", False))
      print(rerun.describe(result), flush=True)
      differ += bool(result["exact"] and result["differ"])
    return 1 if differ else 0
  if getattr(args, "report", False):
    path = report.write(cfg)
  else:
    hours = getattr(args, "hours", None)
    if hours is not None and hours <= 0:
      from controlvla_jax.errors import UserError

      raise UserError(f"--hours {hours}", "give the hours the shard may run, e.g. --hours 2.5")
    deadline = time.time() + 3600 * hours if hours is not None else None
    shard = parse_shard(getattr(args, "shard", "0/1"))
    path = study.run(cfg, shard, deadline, tuple(getattr(args, "only", ())))
  print(f"\nwrote {path}")
  return 0


def parse_shard(text: str) -> tuple[int, int]:
  from controlvla_jax.errors import UserError

  try:
    k, n = (int(x) for x in text.split("/"))
  except ValueError:
    raise UserError(f"--shard {text!r}", "give K/N, e.g. 1/2") from None
  if not 0 <= k < n:
    raise UserError(f"--shard {text!r}: K must be in 0..N-1", "e.g. --shard 0/2 and --shard 1/2")
  return k, n
