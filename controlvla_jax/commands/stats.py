"""`controlvla stats`: compute the normalization statistics of a dataset (or a mixture, or a
config's datasets) once, and store them as JSON for training and serving.

  controlvla stats --data-dir /data --dataset droid                  # DROID 1.0.1, paper's action
  controlvla stats --data-dir data --dataset my_demos --out runs/my_pretrain/norm_stats.json
  controlvla stats --config tiny --out runs/tiny/norm_stats.json     # a config's own datasets

Only poses, grippers and actions are read (no camera), one file per worker thread. The file
is what training takes: `controlvla pretrain --stats FILE` (or data.stats_path); without it,
training looks for <train.workdir>/norm_stats.json and computes it there when it is missing.
Dimensions with (almost) no range are listed: they pass through normalization unscaled.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from controlvla_jax.commands import data_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
  data_args.add_arguments(parser)
  parser.add_argument(
    "--config", help="an experiment in configs/ or a .py file (default: the schema's defaults)"
  )
  data_args.add_overrides(parser, "data.batch_size=8")
  parser.add_argument(
    "--action-space",
    choices=("relative_10d", "droid_7d"),
    help="override data.action_space (and the model's action/proprio dims)",
  )
  parser.add_argument(
    "--out",
    help="JSON path (default: data.stats_path, else "
    "<train.workdir>/norm_stats.json, where training looks for it)",
  )
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def resolve_config(args: argparse.Namespace):
  """The ExperimentConfig the statistics are computed for."""
  from controlvla_jax import config as config_lib
  from controlvla_jax.data import actions

  cfg = (
    config_lib.get(args.config, args.set)
    if args.config
    else config_lib.validate(config_lib.override(config_lib.ExperimentConfig(), args.set))
  )
  cfg = data_args.apply(cfg, args)
  if args.action_space:
    d = actions.dims(args.action_space)
    cfg = dataclasses.replace(
      cfg,
      data=dataclasses.replace(cfg.data, action_space=args.action_space),
      model=cfg.model.replace(action_dim=d, proprio_dim=d),
    )
  return config_lib.validate(cfg)


def run(args: argparse.Namespace) -> int:
  from controlvla_jax.training import preflight

  cfg = resolve_config(args)
  preflight.check_datasets(cfg)  # before any TensorFlow import or statistics pass
  from controlvla_jax.commands import output
  from controlvla_jax.data import stats as stats_lib

  output.load_tensorflow(args.verbose)
  out = pathlib.Path(
    args.out or cfg.data.stats_path or pathlib.Path(cfg.train.workdir) / "norm_stats.json"
  )
  stats = stats_lib.compute_stats(cfg, progress=not args.no_progress)
  stats.save(out)
  for line in stats_lib.degenerate_dims(stats):
    print(f"degenerate dimension (no range; passed through unscaled): {line}")
  print(
    f"norm statistics of {stats.actions.count} actions and {stats.proprio.count} steps "
    f"({cfg.data.action_space}, hash {stats_lib.fingerprint(stats)}) written to {out}; "
    f"train with `controlvla pretrain --stats {out} ...`"
  )
  return 0
