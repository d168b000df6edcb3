"""Experiment configuration schema: frozen dataclasses, one comment per field.

Experiments live in `configs/<name>.py` as a `get_config()` returning an `ExperimentConfig` (an
installed wheel carries them as `controlvla_jax/configs/`); they are looked up by name (with a "did
you mean" on typos) or given as a file path, and overridden from the command line with typed dotted
keys, e.g. `--set train.steps=200 data.batch_size=8`.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import pathlib
import typing

from controlvla_jax import overrides as overrides_lib
from controlvla_jax.errors import UserError
from controlvla_jax.models import config as model_config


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
  # relative_10d's targets: "commanded" = action_dict/cartesian_position (the pose the controller
  # was sent; docs/action_targets.md measures why), "observed" = the next observed pose.
  action_target: str = "commanded"
  normalization: str = (
    "minmax"  # "minmax" (released: pos/gripper to [-1, 1], rotation as is) or "quantile"
  )
  # "pooled" (released): one range per action dimension over every chunk position; "per_step":
  # one per position k of the chunk, so the next actions (a few mm from the query pose) are not
  # scaled by the range of the chunk's far end (docs/sim_policy.md measures it)
  action_stats: str = "pooled"
  proprio: str = (
    "absolute"  # "absolute" pose, or "relative": the released keys (data/actions.py PROPRIO)
  )
  frame_stride: int = 1  # steps between frames and between actions (2 on DROID as released)
  # The demos' recorded rate and the rate the policy runs at, in Hz: when both are set, the frame
  # stride follows from them, round(source / target) (released: DROID 15 -> 7.5 Hz, stride 2;
  # UMI-like fine-tuning demos ~60 -> 20 Hz, stride 3), and a ratio far from an integer is refused.
  source_rate_hz: float = 0.0
  target_rate_hz: float = 0.0
  # The pose the proprio's "rotation w.r.t. start" is taken from (data.proprio="relative"):
  # "episode" (the episode's first pose; the released fine-tuning and serving) or "window" (the
  # window's first frame; the released DROID pre-training), plus N(0, start_pose_noise) on its
  # position and axis-angle, drawn per window at training time (released: 0.05; serving: none).
  start_pose: str = "episode"
  start_pose_noise: float = 0.0
  # The fraction of every frame's width dropped at its left before the resize (the released DROID
  # pre-training keeps columns 90-319 of the 180x320 frames, 90 / 320 = 0.28125, then resizes
  # 180x230 to 224x224; a fraction, so frames decoded at a reduced scale crop alike) and the
  # resize's interpolation ("area" or "cubic", the released one)
  image_crop_left: float = 0.0
  resize_interpolation: str = "area"
  repeat_frame_prob: float = (
    0.0  # before the first grasp, history frames -> the current one (released: 0.5)
  )
  # A corrupt or truncated TFRecord shard (records that do not read back): "refuse" (the run stops
  # with one line naming the file) or "skip" (its unreadable records are dropped, the file named
  # in a warning and counted in the pass's summary line as `bad_shards`)
  bad_shards: str = "refuse"
  success_only: bool = True  # keep episodes whose file_path says "success", where metadata has it
  filter_idle: bool = False  # trim each episode's motionless start and end (DROID/openpi recipe)
  idle_threshold: float = 1e-3  # a step moves when a pose coordinate or the gripper changes more
  batch_size: int = 64  # global batch, split over all processes and devices
  # windows per shuffle pool (per host): whole episodes are read until a pool holds this many
  # windows, which are then handed out in a seeded order (data/stages.py `pooled`)
  shuffle_buffer: int = 10_000
  augment: bool = True  # random crop / rotation / colour jitter at training time
  crop_scale: float = 0.95  # random crop side as a fraction of the frame
  # The server's JPEG round trip of every frame it is sent (0: none): the training frames went
  # through the dataset's JPEG codec, so set it to the quality the dataset was written at (tfds'
  # default: 95) and the policy sees the artifacts it trained on (RESULTS.md measures the skew)
  serve_jpeg_quality: int = 0
  rotation_deg: float = 5.0  # random rotation range, +- degrees
  color_jitter: tuple[float, float, float, float] = (
    0.3,
    0.4,
    0.5,
    0.08,
  )  # brightness, contrast, saturation, hue
  stats_path: str | None = None  # norm statistics JSON; None = <checkpoint dir>/norm_stats.json
  text_encoder: str = "minilm"  # frozen text encoder for instruction embeddings: "minilm" or "clip"
  text_cache_dir: str | None = None  # where embeddings are cached; None = the user's cache dir
  seed: int = 0  # shuffling and augmentation seed (folded with the process index)
  # True: the same config and seed give the same batches bit for bit, and a resume continues the
  # exact stream; False lets parallel stages hand results out as they finish (a little faster)
  deterministic: bool = True
  workers: int = 0  # threads decoding frames per host (and files read at once by stats); 0 = cores
  # Few-shot sets held in memory (data/memory.py): episodes decoded once, windows gathered by
  # index and augmented in JAX on the accelerator; False streams through tf.data (DROID scale).
  in_memory: bool = False
  in_memory_device_bytes: int = (
    8 * 2**30
  )  # frames up to this size live on the accelerator, else on the host

  def __post_init__(self):
    if self.bad_shards not in ("refuse", "skip"):
      raise UserError(f"data.bad_shards={self.bad_shards!r}", "refuse or skip")
    if self.start_pose not in START_POSES:
      raise UserError(f"data.start_pose={self.start_pose!r}", f"one of {', '.join(START_POSES)}")
    if self.resize_interpolation not in INTERPOLATIONS:
      raise UserError(
        f"data.resize_interpolation={self.resize_interpolation!r}",
        f"one of {', '.join(INTERPOLATIONS)}",
      )
    if self.source_rate_hz > 0 and self.target_rate_hz > 0:
      object.__setattr__(self, "frame_stride", stride_for(self.source_rate_hz, self.target_rate_hz))


START_POSES = ("episode", "window")
INTERPOLATIONS = ("area", "cubic")


def stride_for(source_hz: float, target_hz: float) -> int:
  """The frame stride that takes `source_hz` demos to about `target_hz` (within 10%)."""
  ratio = source_hz / target_hz
  stride = max(round(ratio), 1)
  if abs(source_hz / stride - target_hz) > 0.1 * target_hz:
    raise UserError(
      f"demos at {source_hz:g} Hz cannot run at {target_hz:g} Hz with a whole frame stride "
      f"(the nearest, {stride}, gives {source_hz / stride:.3g} Hz)",
      "set data.target_rate_hz to the demos' rate divided by a whole number",
    )
  return stride


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
  lr: float = 1e-4  # peak learning rate of the denoiser and everything not named below
  vision_lr: float = 3e-5  # peak learning rate of the vision encoder and the object encoder
  betas: tuple[float, float] = (0.95, 0.999)  # AdamW betas
  weight_decay: float = 1e-6  # AdamW decoupled weight decay
  warmup_steps: int = 2000  # linear warm-up, then `schedule` to train.steps
  # after the warm-up: "cosine" (decay to 0 at train.steps, the released recipe) or "constant"
  # (the peak to the end, so every kept checkpoint is a valid endpoint of a curve)
  schedule: str = "cosine"
  grad_clip: float = 0.0  # global-norm clipping; 0 disables (the released recipe clips nothing)
  ema_power: float = 0.75  # EMA decay = min(max_decay, 1 - (1 + step) ** -power)
  ema_max_decay: float = 0.9999

  def __post_init__(self):
    if self.schedule not in ("cosine", "constant"):
      raise UserError(f"optim.schedule={self.schedule!r}", "cosine or constant")


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
  mode: str = "full"  # what trains (training/trainable.py): "full" (the paper's and the released
  # recipe: everything but the text encoder), or a gradient-masked preset: "branch" (the object
  # branch only), "branch_denoiser" (all but the ViT)
  train_patterns: tuple[
    str, ...
  ] = ()  # regexes of extra parameter paths that train in a masked mode
  use_pretrained: bool = True  # ablation switch: False starts from random init ("w/o pre-train")
  reuse_norm_stats: bool = True  # take norm statistics from the pre-trained checkpoint


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  steps: int = 100_000  # optimizer steps
  log_every: int = 50  # steps between metric records
  # Mirror the metric records to TensorBoard (tensorboard/) where TensorFlow and TensorBoard
  # import; metrics.jsonl has every record either way. Off spares a run on fake or in-memory
  # batches TensorFlow's import (about 8 CPU s).
  tensorboard: bool = True
  checkpoint_every: int = 5000  # steps between (async) checkpoints
  keep_checkpoints: int = 3  # newest checkpoints kept on disk
  keep_period: int = 0  # checkpoints at multiples of this step are never deleted (0: none)
  workdir: str = "runs/default"  # checkpoints, metrics.jsonl, TensorBoard events, plots
  seed: int = 0  # parameter init and diffusion noise
  fsdp: int = 1  # size of the mesh's fsdp axis; the data axis takes the remaining devices
  fsdp_min_size: int = 2**16  # tensors with fewer elements stay replicated under FSDP
  grad_accum: int = 1  # micro-batches per step: data.batch_size / grad_accum samples at a time
  # > 0: the run's length in passes over the training windows instead of `steps`: steps =
  # ceil(epochs x windows / data.batch_size), the windows counted in the dataset when the run
  # starts (data/budget.py; one window per recorded step, as the released sampler starts one at
  # every raw step; the released fine-tuning runs 801 epochs)
  epochs: float = 0.0
  # The weights a checkpoint's policy item holds, which serving and a fine-tune from it read:
  # "ema" (the moving average) or "raw" (the optimizer's own; the released code deploys and
  # fine-tunes from its raw `model`, keeping the EMA beside it). The EMA is kept in the train
  # state for resuming either way.
  policy_weights: str = "ema"
  # S > 1: train seeds seed..seed+S-1 together, one vmapped step (training/ensemble.py), each
  # an ordinary run in <workdir>_s<seed> (whose config records ensemble=1)
  ensemble: int = 1
  # A step whose loss, gradient or new weights are not finite never updates the state (detected on
  # device, read where the loop syncs anyway: training/divergence.py); then "stop": the run ends at
  # the next log or save naming the step, its newest checkpoint the last finite one; "skip": it
  # trains on and counts the step (metrics.jsonl `skipped_steps`)
  on_non_finite: str = "stop"
  # Several processes: one silent this long (dead or hung) ends the others, each with one line
  # naming it (training/peers.py); JAX's own heartbeat is set longer (peers.heartbeat_s)
  peer_timeout_s: float = 60.0
  # Training-time real-time chunking (models/prefix_training.py): > 0 draws a prefix length d in
  # [0, rtc_max_delay] per example, keeps those d actions clean in the noised chunk and out of
  # the loss, and the server keeps a request's `action_prefix` clean (no guidance); 0: ordinary
  rtc_max_delay: int = 0
  rtc_delay_distribution: str = "uniform"  # of d: "uniform", or "exponential" ~ exp(-d / scale)
  rtc_delay_scale: float = 2.0  # the exponential distribution's scale, in actions

  def __post_init__(self):
    if self.policy_weights not in ("ema", "raw"):
      raise UserError(f"train.policy_weights={self.policy_weights!r}", "ema or raw")
    if self.rtc_max_delay < 0 or self.rtc_delay_distribution not in ("uniform", "exponential"):
      raise UserError(
        f"train.rtc_max_delay={self.rtc_max_delay}, "
        f"train.rtc_delay_distribution={self.rtc_delay_distribution!r}",
        "rtc_max_delay >= 0 (0: off) and a distribution of uniform or exponential",
      )
    if not self.rtc_delay_scale > 0:
      raise UserError(f"train.rtc_delay_scale must be > 0, got {self.rtc_delay_scale}")
    if self.on_non_finite not in ("stop", "skip"):
      raise UserError(f"train.on_non_finite={self.on_non_finite!r}", "stop or skip")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
  model: model_config.PolicyConfig = model_config.PolicyConfig()
  data: DataConfig = DataConfig()
  optim: OptimizerConfig = OptimizerConfig()
  finetune: FinetuneConfig = FinetuneConfig()
  train: TrainConfig = TrainConfig()
  task: str = ""  # the fine-tuning task's instruction (empty for pre-training)
  object_names: tuple[str, ...] = ()  # task objects whose masks feed the object branch, in order


def _config_dir() -> pathlib.Path:
  """configs/ of a checkout, or its copy inside the package of an installed wheel."""
  here = pathlib.Path(__file__).resolve().parent
  packaged = here / "configs"
  return packaged if packaged.is_dir() else here.parent / "configs"


CONFIG_DIR = _config_dir()


def available() -> list[str]:
  """Names of the experiments in configs/; a parameterized file (one with `ARGS`, a tuple of the
  arguments its `get_config(arg)` takes) is listed as `<file>_<arg>` for each argument."""
  names = []
  for path in sorted(CONFIG_DIR.glob("*.py")):
    if path.stem.startswith("_"):
      continue
    args = _arguments(path)
    names += [f"{path.stem}_{a}" for a in args] if args else [path.stem]
  return sorted(names)


def _arguments(path: pathlib.Path) -> tuple[str, ...]:
  """The `ARGS` a config file declares, or (). A literal is read without running the file (the
  study configs import the simulator); any other value (configs/finetune.py names the keys of
  experiments.PAPER_TASKS) runs that one file."""
  import ast

  for node in ast.parse(path.read_text()).body:
    if isinstance(node, ast.Assign) and any(
      isinstance(t, ast.Name) and t.id == "ARGS" for t in node.targets
    ):
      try:
        return tuple(ast.literal_eval(node.value))
      except ValueError:
        return tuple(_module(path).ARGS)
  return ()


def get(name: str, overrides: typing.Sequence[str] = ()) -> ExperimentConfig:
  """Loads an experiment and applies typed `key=value` overrides.

  Args:
    name: a name in configs/ (`tiny`), a parameterized one as `<file>:<arg>` or `<file>_<arg>`
      (`finetune:organize_toy`, `finetune_organize_toy`), or the path of a Python file with a
      `get_config()`.
    overrides: dotted `key=value` strings, each checked against its field's type.
  Raises:
    UserError naming an unknown config (with a "did you mean"), key, type or value.
  """
  cfg = load(name)
  if not isinstance(cfg, ExperimentConfig):
    raise UserError(
      f"{config_path(name)}: get_config() returned {type(cfg).__name__}, not ExperimentConfig"
    )
  return validate(override(cfg, overrides))


def load(name: str):
  """What `get_config()` (or `get_config(arg)`) of a config file returns (an ExperimentConfig, a
  study, a sweep)."""
  path, arg = _resolve(name)
  module = _module(path)
  if not callable(getattr(module, "get_config", None)):
    raise UserError(
      f"{path} has no get_config()",
      "an experiment file defines get_config() returning an ExperimentConfig (see configs/tiny.py)",
    )
  args = tuple(getattr(module, "ARGS", ()))
  if args and arg is None:
    raise UserError(
      f"{path.stem} is a family of experiments",
      f"name one: {', '.join(f'{path.stem}_{a}' for a in args)}",
    )
  if arg is not None and arg not in args:
    close = difflib.get_close_matches(arg, args, n=1)
    raise UserError(
      f"{path.stem} has no experiment {arg!r}",
      f"did you mean {path.stem}_{close[0]}?" if close else f"one of {', '.join(args)}",
    )
  return module.get_config(arg) if args else module.get_config()


def _module(path: pathlib.Path):
  """A config file, run as a module of its own."""
  spec = importlib.util.spec_from_file_location(f"controlvla_configs.{path.stem}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def config_path(name: str) -> pathlib.Path:
  """The file of an experiment given by name or by path."""
  return _resolve(name)[0]


def _resolve(name: str) -> tuple[pathlib.Path, str | None]:
  """(config file, its argument or None) of a name or path."""
  if name.endswith(".py") or "/" in name or "\\" in name:
    path = pathlib.Path(name).expanduser()
    if path.is_file():
      return path, None
    stem = path.name.removesuffix(".py")
    hint = (
      f"the named experiment {stem!r} is `--config {stem}`"
      if stem in available()
      else "give an existing .py file with a get_config(), or a name in configs/"
    )
    raise UserError(f"config file {name} does not exist", hint)
  stem, _, arg = name.partition(":")
  path = CONFIG_DIR / f"{stem}.py"
  if path.exists():
    return path, arg or None
  for family in sorted(CONFIG_DIR.glob("*.py"), key=lambda p: -len(p.stem)):
    rest = name.removeprefix(f"{family.stem}_")
    if rest != name and rest in _arguments(family):
      return family, rest
  raise UserError(f"unknown config {name!r}", unknown_config_hint(name))


def unknown_config_hint(name: str, sizes: typing.Sequence[str] = ()) -> str:
  """ "did you mean ...?" over the experiments (and the model `sizes` a command takes), or the
  list of them; a model size given where an experiment is wanted is said so."""
  names = available()
  pool = list(dict.fromkeys(names + list(sizes) + list(model_config.VARIANTS)))
  close = difflib.get_close_matches(name, pool, n=3, cutoff=0.6)
  close += [n for n in names if name and name in n and n not in close]
  listing = "experiments: " + ", ".join(names)
  if sizes:
    listing = f"model sizes: {', '.join(sizes)}; {listing}"
  if close and close[0] in model_config.VARIANTS and close[0] not in names + list(sizes):
    return (
      f"{close[0]!r} is a model size (for `controlvla info` and `serve --config`), not "
      f"an experiment; {listing}"
    )
  if close:
    return f"did you mean {' or '.join(close[:3])}? {listing}"
  return listing + "; or give the path of a .py file with a get_config()"


def override(cfg, overrides: typing.Sequence[str]):
  """Applies dotted `a.b.c=value` overrides, typed by the schema (see `overrides.py`)."""
  return overrides_lib.apply(cfg, overrides)


POSITIVE = (
  "train.steps",
  "train.log_every",
  "train.checkpoint_every",
  "train.keep_checkpoints",
  "train.fsdp",
  "train.grad_accum",
  "train.ensemble",
  "train.peer_timeout_s",
  "data.batch_size",
  "data.shuffle_buffer",
  "model.obs_horizon",
  "model.action_horizon",
)


def validate(cfg: ExperimentConfig) -> ExperimentConfig:
  """Value checks the types cannot express; returns `cfg` unchanged."""
  flat = flatten(cfg)
  for key in POSITIVE:
    if key in flat and flat[key] < 1:
      raise UserError(f"{key} must be at least 1, got {flat[key]}")
  if cfg.train.keep_period < 0 or cfg.train.keep_period % cfg.train.checkpoint_every:
    raise UserError(
      f"train.keep_period {cfg.train.keep_period} is not 0 or a multiple of "
      f"train.checkpoint_every {cfg.train.checkpoint_every}",
      "a kept checkpoint must be one that is written",
    )
  if cfg.data.batch_size % cfg.train.grad_accum:
    raise UserError(
      f"data.batch_size {cfg.data.batch_size} is not divisible by train.grad_accum "
      f"{cfg.train.grad_accum}"
    )
  if cfg.train.rtc_max_delay >= cfg.model.action_horizon:
    raise UserError(
      f"train.rtc_max_delay {cfg.train.rtc_max_delay} leaves no action of the "
      f"{cfg.model.action_horizon}-step chunk to train on",
      f"use at most {cfg.model.action_horizon - 1}",
    )
  if not 0 < cfg.data.crop_scale <= 1:
    raise UserError(f"data.crop_scale must be in (0, 1], got {cfg.data.crop_scale}")
  if not 0 <= cfg.data.serve_jpeg_quality <= 100:
    raise UserError(
      f"data.serve_jpeg_quality must be 0 (off) or a JPEG quality 1-100, "
      f"got {cfg.data.serve_jpeg_quality}"
    )
  for i, d in enumerate(cfg.data.datasets):
    if d.weight <= 0:
      raise UserError(f"data.datasets[{i}].weight must be > 0, got {d.weight} ({d.name})")
  return cfg


def flatten(cfg) -> dict:
  """{'train.steps': 100000, 'data.datasets': ({'name': ...},), ...} of a config dataclass."""
  return overrides_lib.flatten(to_dict(cfg))


def diff(a, b) -> list[tuple[str, object, object]]:
  """(dotted key, value in a, value in b) of every leaf where two configs differ."""
  fa, fb = flatten(a), flatten(b)
  return [(k, fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]


def to_dict(cfg) -> dict:
  """A JSON-ready dict of any config dataclass (tuples become lists)."""
  return dataclasses.asdict(cfg)


def from_dict(cls, d: dict):
  """Rebuilds a config dataclass from `to_dict` output, checking every key and type."""
  return overrides_lib.from_dict(cls, d)
