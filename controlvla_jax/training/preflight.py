"""Checks that run before any data is read, anything compiles or anything is written.

Each raises a `UserError` that says what is wrong and what to do: a typo found here costs a
second, not a statistics pass and a compilation. `finetune_model` also resolves the model a
fine-tune trains: the pre-trained run's, plus the object branch.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

from controlvla_jax import config as config_lib
from controlvla_jax.config import ExperimentConfig
from controlvla_jax.errors import UserError
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.training import rundir

# Model keys a fine-tune sets itself; every other model key comes from the pre-trained run.
BRANCH_KEYS = ("object_branch", "zero_init_control", "objects")


def check(
  cfg: ExperimentConfig, phase: str, pretrained: str | None, *, data: bool = True
) -> list[str]:
  """Every fast check of a run; `data=False` skips the datasets (batches given by the caller).

  Returns:
    the keys a resume changes (see rundir.check_resume).
  """
  check_objects(cfg)
  check_modes(cfg, phase)
  check_devices(cfg)
  if cfg.data.stats_path and not pathlib.Path(cfg.data.stats_path).is_file():
    raise UserError(
      f"data.stats_path {cfg.data.stats_path} does not exist",
      "write it with `controlvla stats`, or leave data.stats_path unset",
    )
  if phase == "finetune" and cfg.finetune.use_pretrained:
    check_pretrained(pretrained, cfg)
  else:
    check_vision_weights(cfg)
  if data:
    check_datasets(cfg)
  return rundir.check_resume(pathlib.Path(cfg.train.workdir), cfg, phase)


def check_objects(cfg: ExperimentConfig) -> None:
  """The object names (when given) are the masks' channels: one per object, in order."""
  n = cfg.model.objects.num_objects
  if cfg.model.object_branch and cfg.object_names and len(cfg.object_names) != n:
    raise UserError(
      f"object_names {list(cfg.object_names)} name {len(cfg.object_names)} objects "
      f"but model.objects.num_objects={n}",
      f"set model.objects.num_objects={len(cfg.object_names)}",
    )


def check_modes(cfg: ExperimentConfig, phase: str) -> None:
  """finetune.mode, the action space and the text encoder are known names that fit the model."""
  from controlvla_jax.data import actions
  from controlvla_jax.text.embedder import KINDS
  from controlvla_jax.training import trainable

  try:
    trainable.predicate(cfg, phase)
    dim = actions.dims(cfg.data.action_space)
  except UserError:
    raise
  except ValueError as e:
    raise UserError(str(e)) from None
  if cfg.model.action_dim != dim:
    raise UserError(
      f"data.action_space={cfg.data.action_space} has {dim}-D actions but "
      f"model.action_dim={cfg.model.action_dim}",
      f"set model.action_dim={dim} model.proprio_dim={dim}",
    )
  if cfg.data.text_encoder not in KINDS:
    raise UserError(f"data.text_encoder={cfg.data.text_encoder!r} is not one of {', '.join(KINDS)}")


def check_devices(cfg: ExperimentConfig) -> None:
  import jax

  n = jax.device_count()
  if n % cfg.train.fsdp:
    raise UserError(
      f"train.fsdp={cfg.train.fsdp} does not divide the {n} devices",
      "set train.fsdp=1 for one device" if n == 1 else f"set train.fsdp to a divisor of {n}",
    )


def check_datasets(cfg: ExperimentConfig) -> None:
  """Every dataset of the mixture exists where the config says, at the version it names."""
  if not cfg.data.datasets:
    raise UserError(
      "the config names no dataset", "give --data-dir DIR --dataset NAME, or set data.datasets"
    )
  for spec in cfg.data.datasets:
    dataset_dir(spec.name, spec.data_dir)


def dataset_dir(name: str, data_dir: str) -> pathlib.Path:
  """<data_dir>/<name>/<version> of `name` or `name:version` (the newest version when none)."""
  base, (name, _, version) = pathlib.Path(data_dir).expanduser(), name.partition(":")
  if not base.is_dir():
    raise UserError(f"data directory {data_dir} does not exist", "check --data-dir")
  here = sorted(p.name for p in base.iterdir() if p.is_dir() and not p.name.startswith("."))
  if not (base / name).is_dir():
    import difflib

    close = difflib.get_close_matches(name, here, n=1)
    raise UserError(
      f"no dataset {name!r} in {data_dir}",
      f"did you mean {close[0]}?" if close else f"it holds {', '.join(here) or 'nothing'}",
    )
  versions = sorted(p.name for p in (base / name).iterdir() if (p / "dataset_info.json").exists())
  if not versions:
    raise UserError(
      f"{base / name} holds no finished dataset version (no */dataset_info.json)",
      "was it written completely? write it again",
    )
  if version and version not in versions:
    raise UserError(
      f"dataset {name!r} in {data_dir} has no version {version}",
      f"it has {', '.join(versions)}: use {name}:{versions[-1]} or just {name}",
    )
  return base / name / (version or versions[-1])


def check_vision_weights(cfg: ExperimentConfig) -> None:
  path = cfg.model.vision.weights
  if path and not pathlib.Path(os.path.expandvars(os.path.expanduser(path))).exists():
    raise UserError(
      f"model.vision.weights {path} does not exist",
      "convert CLIP weights with `controlvla convert-weights`, or set "
      "model.vision.weights=None to train the ViT from scratch",
    )


def check_pretrained(pretrained: str | None, cfg: ExperimentConfig) -> None:
  """--pretrained is a finished pre-training run whose model the fine-tune's fits."""
  if not pretrained:
    raise UserError(
      "fine-tuning needs --pretrained RUN_DIR",
      "the run directory of a pre-training, or --set finetune.use_pretrained=False",
    )
  pre, phase = rundir.read_config(pretrained, "--pretrained")
  if phase != "pretrain" or pre.model.object_branch:
    raise UserError(
      f"--pretrained {pretrained} is not a pre-training run (it is a {phase} run)",
      "give the run directory of a pre-training",
    )
  if not any(p.name.isdigit() for p in (pathlib.Path(pretrained) / "checkpoints").glob("*")):
    raise UserError(
      f"--pretrained {pretrained} holds no checkpoint yet",
      "wait for its first checkpoint (train.checkpoint_every) or finish it",
    )
  check_fits(pre.model, cfg.model, pretrained)


def check_fits(pre_model, model, pretrained: str) -> None:
  """The fine-tune's model minus its branch builds the pre-trained run's tensors."""
  import jax
  from flax import nnx

  from controlvla_jax import nnx_utils

  base = model.replace(**{k: getattr(pre_model, k) for k in BRANCH_KEYS})
  changed = config_lib.diff(pre_model, base)
  if not changed:
    return
  shapes = lambda m: jax.tree.map(
    lambda x: (x.shape, x.dtype), nnx.state(nnx_utils.abstract(policy_lib.factory(m)), nnx.Param)
  )
  # Another head, or another diffusion target, fits every tensor but reads the denoiser's output
  # as another quantity.
  meaning = lambda m: (m.head, m.diffusion.prediction)
  if shapes(pre_model) != shapes(base) or meaning(pre_model) != meaning(base):
    keys = "; ".join(f"model.{k} is {a!r} there, {b!r} here" for k, a, b in changed)
    raise UserError(
      f"the fine-tune's model does not fit the pre-trained run {pretrained}: {keys}",
      "fine-tuning takes the model from --pretrained: drop these model overrides",
    )


def finetune_model(cfg: ExperimentConfig, pretrained: str, overrides=()) -> ExperimentConfig:
  """`cfg` with the pre-trained run's model, plus the fine-tune's object branch (BRANCH_KEYS)
  and the `model.*` keys of `overrides` (what the user named); a named key that changes the
  pre-trained tensors is refused by `check_fits` later, by name."""
  pre, _ = rundir.read_config(pretrained, "--pretrained")
  model = pre.model.replace(**{k: getattr(cfg.model, k) for k in BRANCH_KEYS})
  named = [o for o in overrides if o.partition("=")[0].strip().startswith("model.")]
  return config_lib.override(dataclasses.replace(cfg, model=model), named)
