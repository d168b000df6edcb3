"""The released ControlVLA PyTorch tensors, by name, onto our parameter paths: strict both ways.

Every released tensor is read or named as deliberately ignored (with the reason), and every
parameter of the target module is written exactly once with its own shape; anything else is an
error that names the tensors. Layouts: torch Linear weights are [out, in] (ours [in, out]);
packed attention projections are [3 D, D] in q, k, v order with heads split H-major; conv
weights are [out, in, kh, kw] (ours [kh, kw, in, out]).

Released names (github ControlVLA/ControlVLA): the denoiser `TransformerForActionKVControlDiffusion`
(input_emb, pos_emb, cond_pos_emb, control_cond_pos_emb, decoder.layers.i.{self_attn,
multihead_attn, linear1, linear2, norm1-3}, ln_f, head), the object encoder `OCObsEncoder`
(key_model_map.<key>.k.{global,empty}_object_embedding, key_model_map_local.<key>.k.{conv1, bn1,
conv2, bn2, fc}).
"""

from __future__ import annotations

from collections.abc import Mapping as MappingType

import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils

BN_EPS = 1e-5  # torch.nn.BatchNorm2d's
MASK_KEY = "camera0_rgb_narrow_objs"  # the released control observation's key


class Mapping:
  """Our parameters gathered from a released state dict, with the tensors it read or ignored."""

  def __init__(self, state: MappingType[str, np.ndarray]):
    self.state = {k: np.asarray(v) for k, v in state.items()}
    self.used: set[str] = set()
    self.missing: list[str] = []
    self.ignored: dict[str, str] = {}  # tensors left out, and why
    self.partial: dict[str, str] = {}  # tensors used in part, and what is left out
    self.params: dict[str, np.ndarray] = {}

  def take(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
    if name not in self.state:
      self.missing.append(name)
      return np.zeros(shape, np.float32)
    value = self.state[name]
    if value.shape != tuple(shape):
      raise ValueError(f"released tensor {name} has shape {value.shape}, expected {tuple(shape)}")
    self.used.add(name)
    return value.astype(np.float32)

  def ignore(self, name: str, why: str) -> None:
    if name in self.state:
      self.ignored[name] = why

  def partly(self, name: str, why: str) -> None:
    if name in self.state:
      self.partial[name] = why

  def put(self, path: str, value: np.ndarray) -> None:
    if path in self.params:
      raise ValueError(f"parameter {path} written twice")
    self.params[path] = np.ascontiguousarray(value, np.float32)

  def finish(self) -> dict[str, np.ndarray]:
    """-> our parameters; raises if a tensor is missing or was neither used nor ignored."""
    extra = sorted(set(self.state) - self.used - set(self.ignored))
    if self.missing or extra:
      raise ValueError(
        f"released weights do not match: missing {sorted(self.missing)}; unexpected {extra}"
      )
    return self.params


def linear(m: Mapping, src: str, dst: str, d_in: int, d_out: int) -> None:
  m.put(f"{dst}/kernel", m.take(f"{src}.weight", (d_out, d_in)).T)
  m.put(f"{dst}/bias", m.take(f"{src}.bias", (d_out,)))


def norm(m: Mapping, src: str, dst: str, d: int) -> None:
  m.put(f"{dst}/scale", m.take(f"{src}.weight", (d,)))
  m.put(f"{dst}/bias", m.take(f"{src}.bias", (d,)))


def _heads(m: Mapping, w_DxD, b_D, dst: str, heads: int) -> None:
  """One third of a packed in-projection ([D, D] torch layout) -> a HeadProjection [D, H, K]."""
  d = w_DxD.shape[0]
  m.put(f"{dst}/kernel", w_DxD.T.reshape(d, heads, d // heads))
  m.put(f"{dst}/bias", b_D.reshape(heads, d // heads))


def attention(m: Mapping, src: str, dst: str, d: int, heads: int, control: bool = False) -> None:
  """nn.MultiheadAttention / the released KVControlMultiheadAttention -> ours."""
  w, b = m.take(f"{src}.in_proj_weight", (3 * d, d)), m.take(f"{src}.in_proj_bias", (3 * d,))
  for i, name in enumerate(("query", "key", "value")):
    _heads(m, w[i * d : (i + 1) * d], b[i * d : (i + 1) * d], f"{dst}/{name}", heads)
  out_w = m.take(f"{src}.out_proj.weight", (d, d))
  m.put(f"{dst}/out/kernel", out_w.T.reshape(heads, d // heads, d))
  m.put(f"{dst}/out/bias", m.take(f"{src}.out_proj.bias", (d,)))
  if control:
    w = m.take(f"{src}.control_in_proj_weight", (3 * d, d))
    b = m.take(f"{src}.control_in_proj_bias", (3 * d,))
    for name in ("control_in_proj_weight", "control_in_proj_bias"):
      m.partly(
        f"{src}.{name}",
        "its first third, the control Q: computed and discarded by the "
        "released forward (the shared Q is used)",
      )
    _heads(m, w[d : 2 * d], b[d : 2 * d], f"{dst}/key_z", heads)
    _heads(m, w[2 * d :], b[2 * d :], f"{dst}/value_z", heads)


def decoder_layer(
  m: Mapping, src: str, dst: str, d: int, heads: int, mlp: int, control: bool
) -> None:
  """The released KVControlTransformerDecoderLayer (or nn.TransformerDecoderLayer) -> DecoderLayer."""
  attention(m, f"{src}self_attn", f"{dst}self_attn", d, heads)
  attention(m, f"{src}multihead_attn", f"{dst}cross_attn", d, heads, control=control)
  linear(m, f"{src}linear1", f"{dst}fc1", d, mlp)
  linear(m, f"{src}linear2", f"{dst}fc2", mlp, d)
  for i in (1, 2, 3):
    norm(m, f"{src}norm{i}", f"{dst}norm{i}", d)


def denoiser(m: Mapping, src: str, dst: str, cfg) -> None:
  """TransformerForActionKVControlDiffusion (or the pre-training TransformerForActionDiffusion)
  -> Denoiser; `cfg` is our PolicyConfig."""
  d, e, a = cfg.denoiser.width, cfg.action_dim, cfg.action_horizon
  linear(m, f"{src}input_emb", f"{dst}action_in", e, d)
  m.put(f"{dst}action_pos", m.take(f"{src}pos_emb", (1, a, d))[0])
  m.put(f"{dst}memory_pos", m.take(f"{src}cond_pos_emb", (1, cfg.memory_length, d))[0])
  if cfg.object_branch:
    m.put(f"{dst}control_pos", m.take(f"{src}control_cond_pos_emb", (1, cfg.control_length, d))[0])
  for i in range(cfg.denoiser.depth):
    decoder_layer(
      m,
      f"{src}decoder.layers.{i}.",
      f"{dst}layers/{i}/",
      d,
      cfg.denoiser.num_heads,
      cfg.denoiser.mlp_ratio * d,
      cfg.object_branch,
    )
  norm(m, f"{src}ln_f", f"{dst}norm_out", d)
  linear(m, f"{src}head", f"{dst}head", d, e)
  m.ignore(f"{src}_dummy_variable", "ModuleAttrMixin's empty device marker")


def _conv_bn(m: Mapping, src: str, conv: str, bn: str, dst: str, c_in: int, c_out: int) -> None:
  """conv3x3 + BatchNorm2d in evaluation mode, folded into one conv (objects.norm="none")."""
  w = m.take(f"{src}{conv}.weight", (c_out, c_in, 3, 3))
  b = m.take(f"{src}{conv}.bias", (c_out,))
  gamma, beta = m.take(f"{src}{bn}.weight", (c_out,)), m.take(f"{src}{bn}.bias", (c_out,))
  mean, var = (
    m.take(f"{src}{bn}.running_mean", (c_out,)),
    m.take(f"{src}{bn}.running_var", (c_out,)),
  )
  m.ignore(f"{src}{bn}.num_batches_tracked", "BatchNorm's update counter (momentum is set)")
  scale = gamma / np.sqrt(var + BN_EPS)
  m.put(f"{dst}{conv}/kernel", w.transpose(2, 3, 1, 0) * scale)
  m.put(f"{dst}{conv}/bias", (b - mean) * scale + beta)


def object_encoder(m: Mapping, src: str, dst: str, cfg, width: int) -> None:
  """OCObsEncoder (sine positions, graycnn shape features) -> ObjectEncoder with norm="none"."""
  if cfg.norm != "none":
    raise ValueError(
      "the released object encoder has BatchNorm2d: load it with objects.norm=none "
      "(its evaluation-mode affine is folded into the convs)"
    )
  c1, c2 = cfg.cnn_channels
  pos, local = f"{src}key_model_map.{MASK_KEY}.", f"{src}key_model_map_local.{MASK_KEY}."
  n = cfg.num_objects
  m.put(
    f"{dst}object_embed",
    np.stack([m.take(f"{pos}{k}.global_object_embedding", (width,)) for k in range(n)]),
  )
  m.put(
    f"{dst}empty_embed",
    np.stack([m.take(f"{pos}{k}.empty_object_embedding", (width,)) for k in range(n)]),
  )
  for k in range(n):
    _conv_bn(m, f"{local}{k}.", "conv1", "bn1", f"{dst}shape_cnns/{k}/", 1, c1)
    _conv_bn(m, f"{local}{k}.", "conv2", "bn2", f"{dst}shape_cnns/{k}/", c1, c2)
    linear(m, f"{local}{k}.fc", f"{dst}shape_cnns/{k}/fc", c2, width)
  m.ignore(f"{src}_dummy_variable", "ModuleAttrMixin's empty device marker")


def load_into(module: nnx.Module, params: dict[str, np.ndarray]) -> None:
  """Writes `params` into `module`'s Params; every Param exactly once, shapes checked."""
  state = nnx.state(module, nnx.Param)
  flat = nnx_utils.flat_state(state)
  missing, extra = sorted(set(flat) - set(params)), sorted(set(params) - set(flat))
  if missing or extra:
    raise ValueError(f"mapped weights do not fit the module: missing {missing}; unexpected {extra}")
  for path, var in flat.items():
    if tuple(var.shape) != params[path].shape:
      raise ValueError(f"{path}: module {tuple(var.shape)} vs mapped {params[path].shape}")
    var[...] = params[path]
  nnx.update(module, state)
