"""A run directory's JSON files, and the check that a resume fits the run it continues.

Layout of a run directory:
  config.json        {"phase", "config": the ExperimentConfig, "pretrained": run dir or null}
  norm_stats.json    the normalization statistics the policy expects
  metrics.jsonl, loss.png, tensorboard/, checkpoints/ (see checkpoints.py)
Nothing is written before `check_resume` has accepted the config: a refused resume leaves every
file as it was.
"""

from __future__ import annotations

import json
import pathlib

import jax

from controlvla_jax import config as config_lib
from controlvla_jax.data.normalize import NormStats
from controlvla_jax.errors import UserError

# Keys a resume may not change: they decide which tensors the run's checkpoints hold. The model's
# name is a label (the metadata's "model"), not an architecture: renaming a variant keeps its runs.
FIXED = ("model.",)
LABELS = ("model.name",)


def read_config(workdir: str | pathlib.Path, flag: str = "run directory"):
  """(ExperimentConfig, phase) a run was started with; `flag` names it in errors (--pretrained)."""
  workdir = pathlib.Path(workdir)
  if not workdir.is_dir():
    raise UserError(
      f"{flag} {workdir} does not exist",
      "give the directory that `controlvla pretrain`/`finetune` wrote (train.workdir)",
    )
  path = workdir / "config.json"
  if not path.exists():
    raise UserError(
      f"{flag} {workdir} is not a run directory: it has no config.json",
      "give the directory that `controlvla pretrain`/`finetune` wrote (train.workdir)",
    )
  d = json.loads(path.read_text())
  return config_lib.from_dict(config_lib.ExperimentConfig, d["config"]), d["phase"]


def write_metadata(
  workdir: pathlib.Path,
  cfg: config_lib.ExperimentConfig,
  phase: str,
  stats: NormStats,
  pretrained: str | None = None,
) -> None:
  """config.json (always: a resume may extend train.steps) and norm_stats.json (when absent)."""
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  if jax.process_index() == 0:
    record = {"phase": phase, "config": config_lib.to_dict(cfg), "pretrained": pretrained}
    (workdir / "config.json").write_text(json.dumps(record, indent=1))
    if not (workdir / "norm_stats.json").exists():
      stats.save(workdir / "norm_stats.json")


def check_resume(workdir: pathlib.Path, cfg: config_lib.ExperimentConfig, phase: str) -> list[str]:
  """Refuses a config that does not fit the run already in `workdir`; writes nothing.

  Returns:
    "key: old -> new" of the keys this resume changes (train.steps, data, ...), empty for a new run.
  Raises:
    UserError naming the differing model keys, or the phase.
  """
  if not (workdir / "config.json").exists():
    return []
  old, old_phase = read_config(workdir)
  if old_phase != phase:
    raise UserError(f"{workdir} holds a {old_phase} run; this is {phase}", "give another --workdir")
  changed = config_lib.diff(old, cfg)
  fixed = [
    f"{k} is {a!r} there, {b!r} here"
    for k, a, b in changed
    if k.startswith(FIXED) and k not in LABELS
  ]
  if fixed:
    raise UserError(
      f"{workdir} was started with another model config: " + "; ".join(fixed),
      "resume with the run's own model config, or give another --workdir",
    )
  return [f"{k}: {a!r} -> {b!r}" for k, a, b in changed]
