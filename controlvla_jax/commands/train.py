"""`controlvla pretrain` and `controlvla finetune`: one module, the phase picked by the command.

The config is built and checked first (typed overrides, the datasets of --data-dir/--dataset,
for a fine-tune the model of --pretrained), then everything else that can fail fast (see
training/preflight.py); only then is data read and anything compiled.
"""

from __future__ import annotations

import argparse

from controlvla_jax.commands import data_args
from controlvla_jax.errors import UserError


def add_common(parser: argparse.ArgumentParser) -> None:
  parser.add_argument(
    "--config",
    required=True,
    help="an experiment in configs/ (e.g. tiny), or the path of a .py file with a get_config()",
  )
  example = "train.steps=200 data.batch_size=8 task='pick up the cube'"
  data_args.add_overrides(parser, example + " object_names=\"['cube', 'bowl']\"")
  parser.add_argument("--workdir", help="the run directory; shorthand for --set train.workdir=DIR")
  parser.add_argument(
    "--stats",
    metavar="FILE_OR_RUN",
    help="norm statistics: the JSON `controlvla stats` wrote, or a run directory "
    "(its norm_stats.json); shorthand for --set data.stats_path=FILE",
  )
  data_args.add_arguments(parser)
  parser.add_argument(
    "--distributed",
    action="store_true",
    help="call jax.distributed.initialize() first; on TPU pods and SLURM the "
    "coordinator is detected, elsewhere give the three flags below",
  )
  parser.add_argument("--coordinator", help="HOST:PORT of process 0 (explicit multi-process)")
  parser.add_argument("--num-processes", type=int, help="processes in all (explicit multi-process)")
  parser.add_argument(
    "--process-id", type=int, help="this process's index (explicit multi-process)"
  )
  parser.add_argument(
    "--no-progress",
    action="store_true",
    help="no progress bar: a loss line every train.log_every steps (log files)",
  )


def resolve_config(args: argparse.Namespace, phase: str, pretrained: str | None = None):
  """The run's ExperimentConfig, or a UserError before anything slow has started."""
  from controlvla_jax import config as config_lib
  from controlvla_jax.training import preflight

  overrides = list(args.set) + ([f"train.workdir={args.workdir}"] if args.workdir else [])
  if args.stats:
    overrides.append(f"data.stats_path={stats_file(args.stats)}")
  cfg = config_lib.validate(data_args.apply(config_lib.get(args.config, overrides), args))
  if phase == "finetune" and pretrained:
    cfg = preflight.finetune_model(cfg, pretrained, overrides)
  return cfg


def stats_file(given: str) -> str:
  """--stats FILE, or RUN_DIR/norm_stats.json for a directory."""
  import pathlib

  path = pathlib.Path(given)
  return str(path / "norm_stats.json") if path.is_dir() else given


def check_run_json(run_dir: str | None, flag: str = "run directory") -> None:
  """A run directory's JSON files parse: one line naming the file that does not (a run stopped
  while writing it, an edit) instead of a JSON decoder's position alone."""
  import json
  import pathlib

  if not run_dir:
    return
  for name in ("config.json", "norm_stats.json"):
    path = pathlib.Path(run_dir) / name
    if not path.is_file():
      continue
    try:
      json.loads(path.read_text())
    except ValueError as e:
      raise UserError(
        f"{flag} {run_dir}: {path} is not valid JSON ({e}): cut short or edited?",
        "restore the file, or start the run again in a new directory",
      ) from None


def run_phase(
  args: argparse.Namespace, phase: str, pretrained: str | None = None, checks=()
) -> int:
  """Resolves and checks the config (`checks`: more fast checks of it, before anything loads or
  is written), then trains."""
  check_run_json(pretrained, "--pretrained")
  cfg = resolve_config(args, phase, pretrained)
  check_run_json(cfg.train.workdir)
  for check in checks:
    check(cfg)
  import jax

  if args.distributed:
    if jax.default_backend() == "cpu" or jax.config.jax_platforms == "cpu":
      jax.config.update("jax_cpu_collectives_implementation", "gloo")
    from controlvla_jax.training import peers

    jax.distributed.initialize(
      args.coordinator,
      args.num_processes,
      args.process_id,
      heartbeat_timeout_seconds=peers.heartbeat_s(cfg.train.peer_timeout_s),
    )
  from controlvla_jax.commands import output
  from controlvla_jax.training import preflight, trainer

  if cfg.train.ensemble > 1:
    return run_ensemble(cfg, phase, pretrained, not args.no_progress, args.verbose)
  changed = preflight.check(cfg, phase, pretrained)
  output.load_tensorflow(args.verbose)
  state = trainer.train(
    cfg, phase, pretrained=pretrained, progress=not args.no_progress, checked=changed
  )
  trainer.say(f"{phase} done: step {int(state.step)}, run directory {cfg.train.workdir}")
  return 0


def run_ensemble(cfg, phase: str, pretrained: str | None, progress: bool, verbose) -> int:
  """train.ensemble = S: the S member runs (seeds train.seed..+S-1) trained together."""
  from controlvla_jax.commands import output
  from controlvla_jax.training import ensemble, trainer

  members = ensemble.members(cfg)
  output.load_tensorflow(verbose)
  states = ensemble.train(members, phase, pretrained=pretrained, progress=progress)
  for c, state in zip(members, states, strict=True):
    trainer.say(f"{phase} done: step {int(state.step)}, run directory {c.train.workdir}")
  return 0
