"""Multi-head attention, and the dual cross-attention of ControlVLA's control branch.

Names: B batch, T query tokens, S memory tokens, D width, H heads, K head width (D = H * K).
Keys/values of a memory are computed by `project_kv` so a caller can compute them once and reuse
them (the DDIM sampler does, once per chunk). A memory is a `Memory`: one or more `KV` parts
attended as one set, so parts that are computed at different times (the step-independent memory
and the time token) need not be concatenated.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

default_init = nnx.initializers.normal(0.02)  # Diffusion Policy / CLIP convention
zeros = nnx.initializers.zeros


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
  """
  if rng is None or rate == 0.0:
    return x
  seeds = jax.random.bits(rng, (2,), jnp.uint32)
  index = jax.lax.iota(jnp.uint32, x.size).reshape(x.shape)
  bits = _fmix32(_fmix32(index ^ seeds[0]) + seeds[1])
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
  """x [..., D] -> [..., H, K] (or the inverse with `merge=True`: [..., H, K] -> [..., D])."""

  def __init__(self, width: int, num_heads: int, *, rngs: nnx.Rngs, merge: bool = False,
               kernel_init=default_init, bias_init=zeros):
    head_dim = width // num_heads
    shape = (num_heads, head_dim, width) if merge else (width, num_heads, head_dim)
    self.merge = merge
    self.kernel = nnx.Param(kernel_init(rngs.params(), shape, jnp.float32))
    self.bias = nnx.Param(bias_init(rngs.params(), (width,) if merge else shape[1:], jnp.float32))

  def __call__(self, x: jax.Array) -> jax.Array:
    eq = "...hk,hkd->...d" if self.merge else "...d,dhk->...hk"
    y = jnp.einsum(eq, x, self.kernel[...])
    bias = self.bias[...]
    return y + bias.reshape((1,) * (y.ndim - bias.ndim) + bias.shape)


def attend(q_BxTxHxK, memory: Memory, *, mask_TxS=None, rate=0.0, rng=None):
  """softmax(Q [K_1; K_2; ..]^T / sqrt(K)) [V_1; V_2; ..] per head, over the memory's parts.

  One part is the textbook attention (`mask_TxS`, True where attention is allowed, applies to
  it). Several parts give the same attention as their concatenation, without it: the denoiser's
  memory keys/values and the time token's come apart, and concatenating them cost 10% of a
  396-token train step (the copy, and the split of its gradient; BENCHMARKS.md). Dropout masks
  are drawn per part then.
  """
  if len(memory.parts) == 1:
    (k, v), = memory.parts
    return _attend_one(q_BxTxHxK, k, v, mask_TxS, rate, rng)
  if mask_TxS is not None:
    raise ValueError("a mask applies to a one-part memory only")
  q = q_BxTxHxK * q_BxTxHxK.shape[-1] ** -0.5
  logits = [jnp.einsum("bthk,bshk->bhts", q, k) for k, _ in memory.parts]
  top = functools.reduce(jnp.maximum, [lg.max(-1, keepdims=True) for lg in logits])
  exps = [jnp.exp(lg - jax.lax.stop_gradient(top)) for lg in logits]
  total = functools.reduce(jnp.add, [e.sum(-1, keepdims=True) for e in exps])
  out = None
  for i, (e, (_, v)) in enumerate(zip(exps, memory.parts, strict=True)):
    w = dropout(e / total, rate, None if rng is None else jax.random.fold_in(rng, i))
    y = jnp.einsum("bhts,bshk->bthk", w, v)
    out = y if out is None else out + y
  return out


def _attend_one(q_BxTxHxK, k_BxSxHxK, v_BxSxHxK, mask_TxS, rate, rng):
  scale = q_BxTxHxK.shape[-1] ** -0.5
  logits_BxHxTxS = jnp.einsum("bthk,bshk->bhts", q_BxTxHxK * scale, k_BxSxHxK)
  if mask_TxS is not None:
    logits_BxHxTxS = jnp.where(mask_TxS, logits_BxHxTxS, jnp.finfo(logits_BxHxTxS.dtype).min)
  weights = dropout(jax.nn.softmax(logits_BxHxTxS, axis=-1), rate, rng)
  return jnp.einsum("bhts,bshk->bthk", weights, v_BxSxHxK)


class MultiHeadAttention(nnx.Module):
  """Self- or cross-attention with separate Q, K, V, O projections."""

  def __init__(self, width: int, num_heads: int, *, rngs: nnx.Rngs, dropout_rate: float = 0.0):
    if width % num_heads:
      raise ValueError(f"width {width} is not divisible by num_heads {num_heads}")
    self.dropout_rate = dropout_rate
    self.query = HeadProjection(width, num_heads, rngs=rngs)
    self.key = HeadProjection(width, num_heads, rngs=rngs)
    self.value = HeadProjection(width, num_heads, rngs=rngs)
    self.out = HeadProjection(width, num_heads, rngs=rngs, merge=True)

  def project_kv(self, memory_BxSxD: jax.Array) -> KV:
    return KV(self.key(memory_BxSxD), self.value(memory_BxSxD))

  def __call__(self, x_BxTxD, *, memory: Memory | None = None, mask_TxS=None, rng=None):
    """Attends x to itself (memory None) or to the precomputed keys/values of `memory`."""
    memory = Memory.of(self.project_kv(x_BxTxD)) if memory is None else memory
    q = self.query(x_BxTxD)
    return self.out(attend(q, memory, mask_TxS=mask_TxS, rate=self.dropout_rate, rng=rng))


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

  def __init__(self, width: int, num_heads: int, *, rngs: nnx.Rngs, dropout_rate: float = 0.0,
               zero_init: bool = True):
    super().__init__(width, num_heads, rngs=rngs, dropout_rate=dropout_rate)
    control_init = zeros if zero_init else default_init
    self.key_z = HeadProjection(width, num_heads, rngs=rngs, kernel_init=control_init, bias_init=zeros)
    self.value_z = HeadProjection(width, num_heads, rngs=rngs, kernel_init=control_init, bias_init=zeros)

  def project_control_kv(self, control_BxSxD: jax.Array) -> KV:
    return KV(self.key_z(control_BxSxD), self.value_z(control_BxSxD))

  def __call__(self, x_BxTxD, *, memory: Memory, control: Memory | None = None, mask_TxS=None,
               rng=None):
    """Cross-attends x to `memory` and, when given, to the control memory `control`.

    The main stream uses `rng` exactly as the plain attention does (same dropout masks), so a
    policy with the branch at zero init reproduces the pre-trained one even in training mode.
    """
    if memory is None:
      raise ValueError("DualCrossAttention is a cross-attention: pass memory=")
    q = self.query(x_BxTxD)
    y = attend(q, memory, mask_TxS=mask_TxS, rate=self.dropout_rate, rng=rng)
    if control is not None:
      r_ctrl = None if rng is None else jax.random.fold_in(rng, 1)
      y = y + attend(q, control, rate=self.dropout_rate, rng=r_ctrl)
    return self.out(y)
