"""Multi-head attention, and the dual cross-attention of ControlVLA's control branch.

Names: B batch, T query tokens, S memory tokens, D width, H heads, K head width (D = H * K).
Keys/values of a memory are computed by `project_kv` so a caller can compute them once and reuse
them (the DDIM sampler does, once per chunk). A memory is a `Memory`: one or more `KV` parts
attended as one set, so parts that are computed at different times (the step-independent memory
and the time token) need not be concatenated.

Precision (`Compute.dtype`): projections and both attention matmuls run in the compute dtype
(float32 or bfloat16) from float32 parameters; the attention logits are produced in float32 and
the softmax runs there. Kernels (`Compute.attention`): "einsum" is the hand-written attention
(dropout on the weights, several memory parts without concatenation); "xla" and "cudnn" go
through `jax.nn.dot_product_attention` (cudnn: the fused flash kernel on a GPU), which has no
dropout, so a call that drops attention weights (the denoiser in training) stays on "einsum";
"auto" is einsum on CPU (measured faster there: BENCHMARKS.md), cudnn on GPU where cuDNN takes
the shapes, xla elsewhere.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from controlvla_jax.models import keys

default_init = nnx.initializers.normal(0.02)  # Diffusion Policy / CLIP convention
zeros = nnx.initializers.zeros


DTYPES = ("float32", "bfloat16")
KERNELS = ("auto", "einsum", "xla", "cudnn")


@dataclasses.dataclass(frozen=True)
class Compute:
  """How a module computes (static: part of the graph, not of the parameters)."""

  dtype: str = "float32"  # matmuls and attention (DTYPES); parameters are float32 regardless
  attention: str = "einsum"  # attention kernel (KERNELS)

  def __post_init__(self):
    if self.dtype not in DTYPES:
      raise ValueError(f"compute_dtype={self.dtype!r}; use one of {DTYPES}")
    if self.attention not in KERNELS:
      raise ValueError(f"attention={self.attention!r}; use one of {KERNELS}")

  @property
  def jnp_dtype(self):
    return jnp.dtype(self.dtype)


FLOAT32 = Compute()


class KV(NamedTuple):
  """Keys and values of one memory part, each [B, S, H, K]."""

  key: jax.Array
  value: jax.Array


class Memory(NamedTuple):
  """The key/value parts of one memory, attended as one set (one softmax over all their keys)."""

  parts: tuple[KV, ...]

  @classmethod
  def of(cls, *parts: KV) -> Memory:
    return cls(tuple(parts))


def dropout(x: jax.Array, rate: float, rng: jax.Array | None) -> jax.Array:
  """Inverted dropout; the identity when `rng` is None (evaluation and sampling).

  The keep mask is a counter-based hash of each element's index, keyed by two words drawn from
  `rng` (murmur3's 32-bit finalizer applied twice: a bijection of the index for each key, so the
  mask is uniform and a different key gives an unrelated mask), not `jax.random.bernoulli`:
  XLA:CPU runs threefry over every element as a rolled loop, which cost 40x more than this one
  fused pass and 8% of a paper-size train step (BENCHMARKS.md). Same `rng`, same mask.
  With per-sample keys ([B], models/keys.py; x [B, ...]) sample b's mask hashes its own
  elements' indices with key b's words, so it does not depend on the rest of the batch.
  """
  if rng is None or rate == 0.0:
    return x
  if keys.is_per_sample(rng):
    seeds = keys.bits(rng, 2).reshape((rng.shape[0], 2) + (1,) * (x.ndim - 1))
    s0, s1 = seeds[:, 0], seeds[:, 1]
    index = jax.lax.iota(jnp.uint32, x[0].size).reshape((1,) + x.shape[1:])
  else:
    s0, s1 = keys.bits(rng, 2)
    index = jax.lax.iota(jnp.uint32, x.size).reshape(x.shape)
  bits = _fmix32(_fmix32(index ^ s0) + s1)
  keep = bits >= jnp.uint32(min(round(rate * 2**32), 2**32 - 1))
  return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


def _fmix32(h: jax.Array) -> jax.Array:
  """murmur3's finalizer: a cheap, well-mixing bijection of uint32."""
  h = h ^ (h >> 16)
  h = h * jnp.uint32(0x85EBCA6B)
  h = h ^ (h >> 13)
  h = h * jnp.uint32(0xC2B2AE35)
  return h ^ (h >> 16)


class HeadProjection(nnx.Module):
  """x [..., D] -> [..., H, K] (or the inverse with `merge=True`: [..., H, K] -> [..., D]), in
  the compute dtype."""

  def __init__(
    self,
    width: int,
    num_heads: int,
    *,
    rngs: nnx.Rngs,
    merge: bool = False,
    kernel_init=default_init,
    bias_init=zeros,
    dtype=jnp.float32,
  ):
    head_dim = width // num_heads
    shape = (num_heads, head_dim, width) if merge else (width, num_heads, head_dim)
    self.merge, self.dtype = merge, jnp.dtype(dtype)
    self.kernel = nnx.Param(kernel_init(rngs.params(), shape, jnp.float32))
    self.bias = nnx.Param(bias_init(rngs.params(), (width,) if merge else shape[1:], jnp.float32))

  def __call__(self, x: jax.Array) -> jax.Array:
    eq = "...hk,hkd->...d" if self.merge else "...d,dhk->...hk"
    y = jnp.einsum(eq, x.astype(self.dtype), self.kernel[...].astype(self.dtype))
    bias = self.bias[...].astype(self.dtype)
    return y + bias.reshape((1,) * (y.ndim - bias.ndim) + bias.shape)


def attend(q_BxTxHxK, memory: Memory, *, mask_TxS=None, rate=0.0, rng=None, kernel="einsum"):
  """softmax(Q [K_1; K_2; ..]^T / sqrt(K)) [V_1; V_2; ..] per head, over the memory's parts.

  One part is the textbook attention (`mask_TxS`, True where attention is allowed, applies to
  it). Several parts give the same attention as their concatenation, without it: the denoiser's
  memory keys/values and the time token's come apart, and concatenating them cost 10% of a
  396-token train step (the copy, and the split of its gradient; BENCHMARKS.md). Dropout masks
  are drawn per part then. `kernel` (see the module docstring) picks the implementation; the
  result is in the dtype of the values, the softmax in float32 either way.
  """
  fallback = kernel == "auto"  # cuDNN where it takes the shapes, else XLA
  if kernel == "auto":
    kernel = auto_kernel(q_BxTxHxK.dtype)
  if kernel != "einsum" and (rate == 0.0 or rng is None):
    return _dot_product(q_BxTxHxK, memory, mask_TxS, kernel, fallback)
  if len(memory.parts) == 1:
    ((k, v),) = memory.parts
    return _attend_one(q_BxTxHxK, k, v, mask_TxS, rate, rng)
  if mask_TxS is not None:
    raise ValueError("a mask applies to a one-part memory only")
  q = q_BxTxHxK * q_BxTxHxK.shape[-1] ** -0.5
  logits = [_logits(q, k) for k, _ in memory.parts]
  top = functools.reduce(jnp.maximum, [lg.max(-1, keepdims=True) for lg in logits])
  exps = [jnp.exp(lg - jax.lax.stop_gradient(top)) for lg in logits]
  total = functools.reduce(jnp.add, [e.sum(-1, keepdims=True) for e in exps])
  out = None
  for i, (e, (_, v)) in enumerate(zip(exps, memory.parts, strict=True)):
    w = dropout(e / total, rate, keys.fold(rng, i)).astype(v.dtype)
    y = jnp.einsum("bhts,bshk->bthk", w, v)
    out = y if out is None else out + y
  return out


def auto_kernel(dtype) -> str:
  """ "auto": einsum on CPU; cudnn on a GPU in 16-bit (cuDNN's flash kernel has no f32); xla."""
  backend = jax.default_backend()
  if backend == "cpu":
    return "einsum"
  if backend == "gpu" and jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
    return "cudnn"
  return "xla"


def _logits(q_BxTxHxK, k_BxSxHxK):
  """Q K^T in float32 (a bf16 matmul that accumulates and writes float32)."""
  return jnp.einsum("bthk,bshk->bhts", q_BxTxHxK, k_BxSxHxK, preferred_element_type=jnp.float32)


def _attend_one(q_BxTxHxK, k_BxSxHxK, v_BxSxHxK, mask_TxS, rate, rng):
  scale = q_BxTxHxK.shape[-1] ** -0.5
  logits_BxHxTxS = _logits(q_BxTxHxK * scale, k_BxSxHxK)
  if mask_TxS is not None:
    logits_BxHxTxS = jnp.where(mask_TxS, logits_BxHxTxS, jnp.finfo(logits_BxHxTxS.dtype).min)
  weights = dropout(jax.nn.softmax(logits_BxHxTxS, axis=-1), rate, rng).astype(v_BxSxHxK.dtype)
  return jnp.einsum("bhts,bshk->bthk", weights, v_BxSxHxK)


def _dot_product(q_BxTxHxK, memory: Memory, mask_TxS, kernel: str, fallback: bool = False):
  """jax.nn.dot_product_attention over the memory's parts (concatenated: it takes one set).
  With `fallback`, a "cudnn" call that cuDNN refuses at trace time (head width, dtype) runs on
  XLA instead; without it the refusal is raised."""
  k, v = (
    jnp.concatenate(x, axis=1) if len(x) > 1 else x[0] for x in zip(*memory.parts, strict=True)
  )
  if mask_TxS is not None and len(memory.parts) > 1:
    raise ValueError("a mask applies to a one-part memory only")
  mask = None if mask_TxS is None else mask_TxS[None, None]
  if kernel == "cudnn" and fallback:
    try:
      return jax.nn.dot_product_attention(q_BxTxHxK, k, v, mask=mask, implementation="cudnn")
    except (NotImplementedError, RuntimeError):  # raised at trace time: shapes cuDNN lacks
      kernel = "xla"
  return jax.nn.dot_product_attention(q_BxTxHxK, k, v, mask=mask, implementation=kernel)


class MultiHeadAttention(nnx.Module):
  """Self- or cross-attention with separate Q, K, V, O projections."""

  def __init__(
    self,
    width: int,
    num_heads: int,
    *,
    rngs: nnx.Rngs,
    dropout_rate: float = 0.0,
    compute: Compute = FLOAT32,
  ):
    if width % num_heads:
      raise ValueError(f"width {width} is not divisible by num_heads {num_heads}")
    self.dropout_rate, self.compute = dropout_rate, compute
    dt = compute.jnp_dtype
    self.query = HeadProjection(width, num_heads, rngs=rngs, dtype=dt)
    self.key = HeadProjection(width, num_heads, rngs=rngs, dtype=dt)
    self.value = HeadProjection(width, num_heads, rngs=rngs, dtype=dt)
    self.out = HeadProjection(width, num_heads, rngs=rngs, merge=True, dtype=dt)

  def _attend(self, q, memory, mask_TxS=None, rng=None):
    return attend(
      q, memory, mask_TxS=mask_TxS, rate=self.dropout_rate, rng=rng, kernel=self.compute.attention
    )

  def project_kv(self, memory_BxSxD: jax.Array) -> KV:
    return KV(self.key(memory_BxSxD), self.value(memory_BxSxD))

  def __call__(self, x_BxTxD, *, memory: Memory | None = None, mask_TxS=None, rng=None):
    """Attends x to itself (memory None) or to the precomputed keys/values of `memory`."""
    memory = Memory.of(self.project_kv(x_BxTxD)) if memory is None else memory
    q = self.query(x_BxTxD)
    return self.out(self._attend(q, memory, mask_TxS, rng))


class DualCrossAttention(MultiHeadAttention):
  """out(softmax(Q K^T) V + softmax(Q K_z^T) V_z), with K_z, V_z = W_z Z + B_z zero at init.

  As the released code (`control_scaled_dot_product_attention`, then the one `out_proj`): the
  two streams are summed before the shared, pre-trained output projection; Q is shared too. The
  branch adds only K_z and V_z (the released packed projection also computes a Q third that it
  discards). With W_z = B_z = 0, V_z = 0 makes the control stream exactly 0, so the layer equals
  the plain cross-attention bit for bit. Its gradients there: V_z's is non-zero (it scales the
  attention weights), K_z's is zero (it is multiplied by V_z = 0) until V_z has moved.
  `zero_init=False` is the "w/o zero-init" ablation: normal(0.02) weights, zero biases.
  """

  def __init__(
    self,
    width: int,
    num_heads: int,
    *,
    rngs: nnx.Rngs,
    dropout_rate: float = 0.0,
    zero_init: bool = True,
    compute: Compute = FLOAT32,
  ):
    super().__init__(width, num_heads, rngs=rngs, dropout_rate=dropout_rate, compute=compute)
    control_init = zeros if zero_init else default_init
    dt = compute.jnp_dtype
    self.key_z = HeadProjection(
      width, num_heads, rngs=rngs, kernel_init=control_init, bias_init=zeros, dtype=dt
    )
    self.value_z = HeadProjection(
      width, num_heads, rngs=rngs, kernel_init=control_init, bias_init=zeros, dtype=dt
    )

  def project_control_kv(self, control_BxSxD: jax.Array) -> KV:
    return KV(self.key_z(control_BxSxD), self.value_z(control_BxSxD))

  def __call__(
    self, x_BxTxD, *, memory: Memory, control: Memory | None = None, mask_TxS=None, rng=None
  ):
    """Cross-attends x to `memory` and, when given, to the control memory `control`.

    The main stream uses `rng` exactly as the plain attention does (same dropout masks), so a
    policy with the branch at zero init reproduces the pre-trained one even in training mode.
    In bfloat16 too: V_z = 0 exactly, so the control stream adds exact zeros.
    """
    if memory is None:
      raise ValueError("DualCrossAttention is a cross-attention: pass memory=")
    q = self.query(x_BxTxD)
    y = self._attend(q, memory, mask_TxS, rng)
    if control is not None:
      y = y + self._attend(q, control, None, keys.fold(rng, 1))
    return self.out(y)
