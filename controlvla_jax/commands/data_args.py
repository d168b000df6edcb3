"""`--data-dir`, `--dataset` and `--split`: the datasets of a command, in place of the config's;
and `--set`, the typed overrides every config-reading command takes (`add_overrides`).

--data-dir D --dataset my_demos                       one dataset
--data-dir D --dataset droid_100=3 my_demos=1         a mixture, sampled 3:1
--data-dir D1 D2 --dataset droid my_demos:1.0.1       one data_dir per dataset, in order
"""

from __future__ import annotations

import argparse
import dataclasses

from controlvla_jax.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument(
    "--data-dir",
    nargs="+",
    action="extend",
    metavar="DIR",
    help="TFDS data_dir holding <dataset>/<version>/: one for every --dataset, "
    "or one per dataset, in order",
  )
  parser.add_argument(
    "--dataset",
    nargs="+",
    action="extend",
    metavar="NAME[:VERSION][=WEIGHT]",
    help="dataset(s) in DROID's schema, replacing the config's data.datasets; "
    "several make a mixture sampled by WEIGHT (default 1)",
  )
  parser.add_argument(
    "--split",
    help="TFDS split of every --dataset, slicing allowed: train[:10] "
    "(default: the config's, train)",
  )


def specs(args: argparse.Namespace):
  """The DatasetSpecs the flags name, or None when they name none."""
  from controlvla_jax.config import DatasetSpec

  names, dirs = args.dataset or [], args.data_dir or []
  if not names and not dirs:
    if args.split:
      raise UserError("--split goes with --dataset")
    return None
  if not names or not dirs:
    raise UserError(
      "give --data-dir and --dataset together", "e.g. --data-dir data --dataset my_demos"
    )
  if len(dirs) not in (1, len(names)):
    raise UserError(
      f"{len(dirs)} --data-dir for {len(names)} --dataset",
      "give one --data-dir for all, or one per --dataset",
    )
  dirs = dirs * len(names) if len(dirs) == 1 else dirs
  out = []
  for item, data_dir in zip(names, dirs, strict=True):
    name, sep, weight = item.rpartition("=") if "=" in item else (item, "", "")
    try:
      w = float(weight) if sep else 1.0
    except ValueError:
      raise UserError(
        f"--dataset {item}: the weight after '=' must be a number",
        "e.g. --dataset droid=3 my_demos=1",
      ) from None
    out.append(DatasetSpec(name=name, data_dir=data_dir, weight=w, split=args.split or "train"))
  return tuple(out)


def apply(cfg, args: argparse.Namespace):
  """`cfg` with the flags' datasets (unchanged without the flags)."""
  datasets = specs(args)
  if datasets is None:
    return cfg
  return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, datasets=datasets))


def add_overrides(parser: argparse.ArgumentParser, example: str) -> None:
  """`--set KEY=VALUE ...` (repeatable): typed overrides of the config (overrides.py)."""
  parser.add_argument(
    "--set",
    nargs="*",
    action="extend",
    default=[],
    metavar="KEY=VALUE",
    help=f"typed overrides, e.g. {example}",
  )
