"""Experiment configuration schema: frozen dataclasses, one comment per field.

Experiments live in `configs/<name>.py` as a `get_config()` returning an `ExperimentConfig`; they
are looked up by name (with a "did you mean" on typos) and overridden from the command line with
dotted keys, e.g. `--set train.steps=200 data.batch_size=8`.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import importlib.util
import pathlib
import types
import typing

from controlvla_jax.models import config as model_config

CONFIG_DIR = pathlib.Path(__file__).resolve().parent.parent / "configs"


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
  name: str  # TFDS dataset name, e.g. "droid", "droid_100" or a dataset the project wrote
  data_dir: str  # folder holding <name>/<version>/ (the TFDS data_dir)
  weight: float = 1.0  # sampling weight in a mixture (normalized over the mixture)
  split: str = "train"  # TFDS split, slicing allowed ("train[:90%]")


@dataclasses.dataclass(frozen=True)
class DataConfig:
  datasets: tuple[DatasetSpec, ...] = ()  # the mixture; every entry in DROID's schema
  image_key: str = "wrist_image_left"  # which observation/<camera> feeds the policy
  action_space: str = "relative_10d"  # "relative_10d" (paper) or "droid_7d" (DROID's own action)
  success_only: bool = True  # keep episodes whose file_path says "success", where metadata has it
  batch_size: int = 64  # global batch, split over all processes and devices
  shuffle_buffer: int = 10_000  # windows held for shuffling (per host)
  augment: bool = True  # random crop / rotation / colour jitter at training time
  crop_scale: float = 0.95  # random crop side as a fraction of the frame
  rotation_deg: float = 5.0  # random rotation range, +- degrees
  color_jitter: tuple[float, float, float, float] = (0.3, 0.4, 0.5, 0.08)  # brightness, contrast, saturation, hue
  stats_path: str | None = None  # norm statistics JSON; None = <checkpoint dir>/norm_stats.json
  text_encoder: str = "minilm"  # frozen text encoder for instruction embeddings: "minilm" or "clip"
  text_cache_dir: str | None = None  # where embeddings are cached; None = the user's cache dir
  seed: int = 0  # shuffling and augmentation seed (folded with the process index)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
  lr: float = 1e-4  # peak learning rate of the denoiser and everything not named below
  vision_lr: float = 3e-5  # peak learning rate of the vision encoder and the object encoder
  betas: tuple[float, float] = (0.95, 0.999)  # AdamW betas
  weight_decay: float = 1e-6  # AdamW decoupled weight decay
  warmup_steps: int = 2000  # linear warm-up, then cosine decay to 0 at train.steps
  grad_clip: float = 0.0  # global-norm clipping; 0 disables (the released recipe clips nothing)
  ema_power: float = 0.75  # EMA decay = min(max_decay, 1 - (1 + step) ** -power)
  ema_max_decay: float = 0.9999


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
  mode: str = "full"  # what trains (training/trainable.py): "full" (the paper's and the released
  # recipe: everything but the text encoder), or a gradient-masked preset: "branch" (the object
  # branch only), "branch_denoiser" (all but the ViT)
  train_patterns: tuple[str, ...] = ()  # regexes of extra parameter paths that train in a masked mode
  use_pretrained: bool = True  # ablation switch: False starts from random init ("w/o pre-train")
  reuse_norm_stats: bool = True  # take norm statistics from the pre-trained checkpoint


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  steps: int = 100_000  # optimizer steps
  log_every: int = 50  # steps between metric records
  checkpoint_every: int = 5000  # steps between (async) checkpoints
  keep_checkpoints: int = 3  # newest checkpoints kept on disk
  workdir: str = "runs/default"  # checkpoints, metrics.jsonl, TensorBoard events, plots
  seed: int = 0  # parameter init and diffusion noise
  fsdp: int = 1  # size of the mesh's fsdp axis; the data axis takes the remaining devices
  fsdp_min_size: int = 2**16  # tensors with fewer elements stay replicated under FSDP


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
  model: model_config.PolicyConfig = model_config.PolicyConfig()
  data: DataConfig = DataConfig()
  optim: OptimizerConfig = OptimizerConfig()
  finetune: FinetuneConfig = FinetuneConfig()
  train: TrainConfig = TrainConfig()
  task: str = ""  # the fine-tuning task's instruction (empty for pre-training)
  object_names: tuple[str, ...] = ()  # task objects whose masks feed the object branch, in order


def available() -> list[str]:
  return sorted(p.stem for p in CONFIG_DIR.glob("*.py") if not p.stem.startswith("_"))


def get(name: str, overrides: typing.Sequence[str] = ()) -> ExperimentConfig:
  """Loads `configs/<name>.py:get_config()` and applies `key=value` overrides."""
  path = CONFIG_DIR / f"{name}.py"
  if not path.exists():
    close = difflib.get_close_matches(name, available(), n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise ValueError(f"Unknown config {name!r}.{hint} Available: {', '.join(available())}")
  spec = importlib.util.spec_from_file_location(f"controlvla_configs.{name}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return override(module.get_config(), overrides)


def override(cfg, overrides: typing.Sequence[str]):
  """Applies dotted `a.b.c=value` overrides; values are Python literals or bare strings."""
  for item in overrides:
    key, sep, raw = item.partition("=")
    if not sep:
      raise ValueError(f"Override {item!r} is not of the form key=value")
    cfg = _set(cfg, key.strip().split("."), _parse(raw.strip()))
  return cfg


def _parse(raw: str):
  try:
    return ast.literal_eval(raw)
  except (ValueError, SyntaxError):
    return raw


def _set(obj, keys: list[str], value):
  names = [f.name for f in dataclasses.fields(obj)]
  if keys[0] not in names:
    close = difflib.get_close_matches(keys[0], names, n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise ValueError(f"{type(obj).__name__} has no field {keys[0]!r}.{hint}")
  current = getattr(obj, keys[0])
  if len(keys) > 1:
    value = _set(current, keys[1:], value)
  else:
    value = _coerce(typing.get_type_hints(type(obj))[keys[0]], value)
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
      value = float(value)
    if current is not None and dataclasses.is_dataclass(current) != dataclasses.is_dataclass(value):
      raise ValueError(f"Cannot set {keys[0]!r} ({type(current).__name__}) to {value!r}")
  return dataclasses.replace(obj, **{keys[0]: value})


def to_dict(cfg) -> dict:
  """A JSON-ready dict of any config dataclass (tuples become lists)."""
  return dataclasses.asdict(cfg)


def from_dict(cls, d: dict):
  """Rebuilds a config dataclass from `to_dict` output, checking every key."""
  hints = typing.get_type_hints(cls)
  names = {f.name for f in dataclasses.fields(cls)}
  unknown = set(d) - names
  if unknown:
    raise ValueError(f"{cls.__name__} has no fields {sorted(unknown)}")
  return cls(**{k: _coerce(hints[k], v) for k, v in d.items()})


def _coerce(hint, value):
  origin, args = typing.get_origin(hint), typing.get_args(hint)
  if dataclasses.is_dataclass(hint) and isinstance(value, dict):
    return from_dict(hint, value)
  if origin is tuple and isinstance(value, (list, tuple)):
    if len(args) == 2 and args[1] is Ellipsis:
      return tuple(_coerce(args[0], v) for v in value)
    return tuple(_coerce(a, v) for a, v in zip(args, value))
  if origin in (typing.Union, types.UnionType):
    inner = [a for a in args if a is not type(None)]
    return None if value is None else _coerce(inner[0], value)
  return value
