"""`controlvla import-released CKPT --out RUN_DIR`: start from the authors' released weights.

Reads a checkpoint saved by the released workspace (torch.save with dill: cfg, state_dicts,
pickles; torch is needed by this command only, and neither omegaconf nor the released code:
their pickled classes are read as plain records), takes the raw `model` policy (what the
released eval_controlvla.py deploys and its fine-tuning resumes from; `--state ema_model` takes
the EMA copy the workspace also keeps), reads
our model config from the tensor shapes (weights/released_policy.py; attention heads from the
checkpoint's cfg, else --num-heads), maps every tensor strictly (a missing or unexpected tensor
is refused, by name), turns the released normalizer into our min-max statistics, and writes a
run directory (config.json, norm_stats.json, checkpoints/) that `finetune --pretrained` and
`serve --checkpoint` accept.

  controlvla import-released data/rgb_propri_10Hz-droid/checkpoints/latest.ckpt --out runs/released
"""

from __future__ import annotations

import argparse
import builtins
import dataclasses
import pathlib
import pickle
import types

import numpy as np

from controlvla_jax.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("checkpoint", help="a .ckpt the released workspace saved")
  parser.add_argument("--out", required=True, help="the run directory to write")
  parser.add_argument(
    "--num-heads",
    type=int,
    default=None,
    help="the denoiser's attention heads (default: the checkpoint's cfg, else 4)",
  )
  parser.add_argument(
    "--vision-heads",
    type=int,
    default=None,
    help="the ViT's attention heads (default: width / 64, CLIP's)",
  )
  parser.add_argument(
    "--state",
    choices=["ema_model", "model"],
    default=None,
    help="which policy of the checkpoint (default: model, the one the released code deploys)",
  )
  parser.add_argument(
    "--task", default=None, help="the instruction (default: the cfg's language_condition)"
  )


class _Record:
  """Any class of the released stack (omegaconf, hydra, diffusion_policy), read as its state."""

  def __new__(cls, *args, **kwargs):
    return object.__new__(cls)

  def __init__(self, *args, **kwargs):
    self.args = args

  def __setstate__(self, state):
    self.state = state

  def __call__(self, *args, **kwargs):  # a record that stands for a callable (a factory)
    return _Record(*args)


class _Unpickler(pickle.Unpickler):
  def find_class(self, module, name):
    if (module, name) == ("dill._dill", "_load_type"):  # dill's name for a builtin type
      return lambda type_name: getattr(builtins, type_name, object)
    try:
      return super().find_class(module, name)
    except (ImportError, AttributeError):
      return type(name, (_Record,), {"where": f"{module}.{name}"})


_PICKLE = types.SimpleNamespace(
  Unpickler=_Unpickler,
  load=lambda f, **kw: _Unpickler(f, **kw).load(),
  __name__="controlvla_released_pickle",
)


def _plain(node):
  """An omegaconf DictConfig / ListConfig / value node read as _Records -> dict / list / value."""
  if isinstance(node, _Record):
    state = getattr(node, "state", None)
    state = state[1] if isinstance(state, tuple) and len(state) == 2 else state
    if isinstance(state, dict) and "_content" in state:
      return _plain(state["_content"])
    if isinstance(state, dict) and "_val" in state:
      return _plain(state["_val"])
    return None
  if isinstance(node, dict):
    return {k: _plain(v) for k, v in node.items()}
  if isinstance(node, (list, tuple)):
    return [_plain(v) for v in node]
  return node


@dataclasses.dataclass
class ReleasedCheckpoint:
  state: dict[str, np.ndarray]  # the policy's state dict, numpy
  cfg: dict  # the training cfg as plain values ({} when it cannot be read)
  step: int
  which: str  # "ema_model" or "model"


def read_checkpoint(path, which: str | None = None) -> ReleasedCheckpoint:
  import torch  # the one command that needs it

  payload = torch.load(
    pathlib.Path(path), map_location="cpu", pickle_module=_PICKLE, weights_only=False
  )
  dicts = payload.get("state_dicts", {})
  which = which or "model"  # the released eval and fine-tuning both load state_dicts['model']
  if which not in dicts:
    raise UserError(
      f"{path} holds no {which!r} state dict (it has {sorted(dicts)})",
      "give a checkpoint the released workspace saved",
    )
  state = {k: v.detach().cpu().numpy() for k, v in dicts[which].items()}
  pickles = payload.get("pickles", {})
  step = int(pickle.loads(pickles["global_step"])) if "global_step" in pickles else 0
  try:
    cfg = _plain(payload.get("cfg")) or {}
  except Exception:  # noqa: BLE001 - a cfg we cannot read only costs the defaults
    cfg = {}
  return ReleasedCheckpoint(state, cfg if isinstance(cfg, dict) else {}, step, which)


def norm_stats(state):
  """The released LinearNormalizer -> our min-max NormStats (exact: x_n = x * scale + offset
  is our (x - mid) / half with [lo, hi] = [(-1 - offset) / scale, (1 - offset) / scale];
  identity entries come out as [-1, 1])."""
  from controlvla_jax.data.normalize import NormStats, Stats
  from controlvla_jax.weights import released_policy

  norm = released_policy.normalizer(state)

  def stats(*keys):
    scale = np.concatenate([norm[k][0] for k in keys]).astype(np.float64)
    offset = np.concatenate([norm[k][1] for k in keys]).astype(np.float64)
    lo, hi = (-1.0 - offset) / scale, (1.0 - offset) / scale
    return Stats(mean=(lo + hi) / 2, std=(hi - lo) / 2, q01=lo, q99=hi, count=0, min=lo, max=hi)

  keys = released_policy.low_dim_keys(state)
  return NormStats(stats("action"), stats(*keys), action_space="relative_10d", scheme="minmax")


def convert(ckpt: ReleasedCheckpoint, num_heads=None, vision_heads=None):
  """-> (PolicyConfig, our policy module with the released weights, the Mapping)."""
  import jax

  from controlvla_jax.models import policy as policy_lib, released
  from controlvla_jax.weights import released_policy

  heads = num_heads or (ckpt.cfg.get("policy") or {}).get("n_head") or 4
  try:
    cfg = released_policy.infer_config(ckpt.state, num_heads=int(heads), vision_heads=vision_heads)
    params, mapping = released_policy.policy_params(ckpt.state, cfg)
  except (KeyError, ValueError) as e:
    raise UserError(
      f"the checkpoint's {ckpt.which} is not a released ControlVLA policy: {e}",
      "every tensor must be used or deliberately ignored",
    ) from e
  model = policy_lib.create(cfg, jax.random.key(0))
  released.load_into(model, params)
  return cfg, model, mapping


def run(args: argparse.Namespace) -> int:
  import jax
  from flax import nnx

  from controlvla_jax import config as config_lib, experiments
  from controlvla_jax.training import checkpoints, rundir

  ckpt = read_checkpoint(args.checkpoint, args.state)
  cfg, model, mapping = convert(ckpt, args.num_heads, args.vision_heads)
  task = (
    args.task
    if args.task is not None
    else (((ckpt.cfg.get("task") or {}).get("dataset") or {}).get("language_condition") or "")
  )
  # The released low-dim keys are the relative proprio's (data/actions.PROPRIO): the run then
  # reads (and its server computes) proprio the released way, from absolute poses.
  released = experiments.RELEASED_FINETUNE_DATA if cfg.proprio_keys == (3, 6, 6, 1) else {}
  exp = config_lib.ExperimentConfig(
    model=cfg,
    data=config_lib.DataConfig(text_encoder="clip", **released),
    task=str(task),
    train=config_lib.TrainConfig(steps=ckpt.step, workdir=str(args.out)),
  )
  phase = "finetune" if cfg.object_branch else "pretrain"
  out = pathlib.Path(args.out)
  rundir.write_metadata(out, exp, phase, norm_stats(ckpt.state), pretrained=None)
  mngr = checkpoints.manager(out)
  checkpoints.save(mngr, ckpt.step, {"step": np.zeros((), np.int32)}, nnx.state(model, nnx.Param))
  mngr.wait_until_finished()
  mngr.close()
  n = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(nnx.state(model, nnx.Param)))
  print(
    f"imported {ckpt.which} of {args.checkpoint} (step {ckpt.step}) into {out}: {phase} policy, "
    f"{n:,d} parameters; {len(mapping.used)} tensors used, {len(mapping.ignored)} ignored"
  )
  for name, why in sorted(mapping.partial.items()):
    print(f"  in part: {name}: {why}")
  return 0
