"""The denoising transformer decoder (the released ControlVLA denoiser, with its branch), and
the action head around it (`ActionHead`: DDPM/DDIM noise prediction or flow matching's velocity).

The decoder runs over the T_a noisy action tokens and cross-attends to the memory
[obs tokens, text token, time token]; with the object branch, every cross-attention also attends
to the control memory [object tokens of the current frame, time token], each memory with its
own learned positional embedding. Only the time token changes across denoising steps, so
keys/values of the rest of both memories are computed once (`encode_memory`) and reused by every
step (`__call__`). Layer for layer as the released `TransformerForActionKVControlDiffusion`:
pre-LN (LayerNorm eps 1e-5), exact GELU, no dropout on the embeddings (`embedding_dropout`
switches it on, as Diffusion Policy had it), self-attention not causal unless
`causal_self_attention`.

The head (`cfg.head`) decides only what the decoder's output means, how a training input is
made and how a chunk is sampled; the decoder, both memories, the dual attention and the time
token are the same for both (the time token embeds the head's time: a DDPM step, or flow
matching's t in [0, 1] times `flow.time_scale`).

Precision: matmuls and attention in `cfg.compute_dtype`, the residual stream, LayerNorms and
the predicted noise in float32 (so the loss and the DDIM update are float32). Randomness: one
key per sample (keys.py), so a batch split into micro-batches draws the same numbers.
Each layer can be rematerialized (`cfg.remat`, models/remat.py).

Names: B batch, A action tokens (T_a), M memory tokens without time, C control tokens without
time, D width, E action dim.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Bool, Float, Float32, Key, Real

from controlvla_jax import keys
from controlvla_jax.models import attention, diffusion, flow, prefix_training, remat
from controlvla_jax.models.attention import KV, Memory
from controlvla_jax.models.config import PolicyConfig

init = attention.default_init
LAYER_NORM_EPS = 1e-5  # torch.nn.LayerNorm's, which the released decoder uses


_fold = keys.fold


class Cache(NamedTuple):
  """Per-layer keys/values of one memory and of the control memory ([B or S, tokens, H, K])."""

  memory: tuple[KV, ...]
  control: tuple[KV, ...] | None  # None without the object branch


def time_embedding(t_B: jax.Array, dim: int) -> jax.Array:
  """Diffusion Policy's `SinusoidalPosEmb`: [B] -> [B, dim], [sin | cos], frequencies
  10000^(-i / (dim/2 - 1))."""
  half = dim // 2
  freqs = jnp.exp(
    jnp.arange(half, dtype=jnp.float32) * jnp.float32(-math.log(10000.0) / (half - 1))
  )
  angles = t_B.astype(jnp.float32)[:, None] * freqs[None, :]
  return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


class ActionHead(NamedTuple):
  """The action head of `cfg.head`: the one place the loss and the sampler read it from."""

  # (x0 [B, A, E], r_noise, r_perturb, r_t: [B] keys) -> (x_t, t [B], the denoiser's target)
  training_example: Callable
  # (fn(x_t, t, i) -> the denoiser's output, noise, prefix=, hard=, clean=) -> x_0: the sampler
  sample: Callable
  step_times: np.ndarray  # [S]: t of each sampling step, in the order the sampler runs them
  time_scale: float | None  # the time embedding reads t * time_scale (None: t as it is)


def action_head(cfg: PolicyConfig) -> ActionHead:
  """diffusion: DDPM epsilon targets, DDIM steps; flow: velocity targets, Euler steps."""
  if cfg.head == "flow":
    return ActionHead(
      functools.partial(flow.training_example, cfg.flow),
      functools.partial(flow.euler_sample, cfg=cfg.flow),
      flow.euler_times(cfg.flow)[:-1],
      cfg.flow.time_scale,
    )
  return ActionHead(
    functools.partial(diffusion.training_example, cfg.diffusion),
    functools.partial(diffusion.ddim_sample, cfg=cfg.diffusion),
    diffusion.ddim_timesteps(cfg.diffusion),
    None,
  )


class DecoderLayer(nnx.Module):
  """Pre-LN: x += SA(LN x); x += CA(LN x, memory[, control]); x += FFN(LN x)."""

  def __init__(self, cfg: PolicyConfig, *, rngs: nnx.Rngs):
    d, h, p = cfg.denoiser.width, cfg.denoiser.num_heads, cfg.denoiser.dropout
    c, dt = cfg.compute, cfg.compute.jnp_dtype
    self.rate = p
    norm = lambda: nnx.LayerNorm(d, epsilon=LAYER_NORM_EPS, rngs=rngs)
    self.norm1 = norm()
    self.self_attn = attention.MultiHeadAttention(d, h, rngs=rngs, dropout_rate=p, compute=c)
    self.norm2 = norm()
    if cfg.object_branch:
      self.cross_attn = attention.DualCrossAttention(
        d, h, rngs=rngs, dropout_rate=p, zero_init=cfg.zero_init_control, compute=c
      )
    else:
      self.cross_attn = attention.MultiHeadAttention(d, h, rngs=rngs, dropout_rate=p, compute=c)
    self.norm3 = norm()
    self.fc1 = nnx.Linear(d, cfg.denoiser.mlp_ratio * d, kernel_init=init, dtype=dt, rngs=rngs)
    self.fc2 = nnx.Linear(cfg.denoiser.mlp_ratio * d, d, kernel_init=init, dtype=dt, rngs=rngs)

  def __call__(
    self, x_BxAxD, *, memory: Memory, control: Memory | None = None, self_mask_AxA=None, rng=None
  ):
    drop = lambda y, i: attention.dropout(y, self.rate, _fold(rng, i))
    y = self.self_attn(self.norm1(x_BxAxD), mask_TxS=self_mask_AxA, rng=_fold(rng, 0))
    x = x_BxAxD + drop(y, 1)
    if control is None:
      y = self.cross_attn(self.norm2(x), memory=memory, rng=_fold(rng, 2))
    else:
      y = self.cross_attn(self.norm2(x), memory=memory, control=control, rng=_fold(rng, 2))
    x = x + drop(y, 3)
    y = self.fc2(drop(jax.nn.gelu(self.fc1(self.norm3(x)), approximate=False), 4))
    return x + drop(y, 5)


class Denoiser(nnx.Module):
  def __init__(self, cfg: PolicyConfig, *, rngs: nnx.Rngs):
    d, dt = cfg.denoiser.width, cfg.compute.jnp_dtype
    self.cfg = cfg
    self.action_in = nnx.Linear(cfg.action_dim, d, kernel_init=init, dtype=dt, rngs=rngs)
    self.action_pos = nnx.Param(init(rngs.params(), (cfg.action_horizon, d)))
    self.memory_pos = nnx.Param(init(rngs.params(), (cfg.memory_length, d)))
    self.layers = nnx.List([DecoderLayer(cfg, rngs=rngs) for _ in range(cfg.denoiser.depth)])
    self.norm_out = nnx.LayerNorm(d, epsilon=LAYER_NORM_EPS, rngs=rngs)
    self.head = nnx.Linear(d, cfg.action_dim, kernel_init=init, dtype=dt, rngs=rngs)
    if cfg.object_branch:  # created last, so the pre-trained parameters keep their init keys
      # std 1: the released `control_cond_pos_emb` keeps its torch.randn init (its _init_weights
      # re-draws only pos_emb and cond_pos_emb at 0.02).
      self.control_pos = nnx.Param(
        nnx.initializers.normal(1.0)(rngs.params(), (cfg.control_length, d))
      )

  def _embed_dropout(self, x, rng):
    return attention.dropout(x, self.cfg.denoiser.embedding_dropout, rng)

  def encode_memory(self, memory_BxMxD, control_BxCxD=None, rng=None) -> Cache:
    """Per-layer keys/values of the step-independent memory tokens (positions added)."""
    m = memory_BxMxD.shape[1]
    memory = self._embed_dropout(memory_BxMxD + self.memory_pos[None, :m], _fold(rng, 0))
    kv = tuple(layer.cross_attn.project_kv(memory) for layer in self.layers)
    if control_BxCxD is None:
      return Cache(kv, None)
    c = control_BxCxD.shape[1]
    control = self._embed_dropout(control_BxCxD + self.control_pos[None, :c], _fold(rng, 1))
    return Cache(kv, tuple(layer.cross_attn.project_control_kv(control) for layer in self.layers))

  def time_kv(self, t_S: jax.Array) -> Cache:
    """Per-layer keys/values of the time token at the head's times t_S [S] (DDPM steps, or flow
    matching's t).

    Returns:
      A Cache of [S, 1, H, K] leaves (control None without the object branch). A sampler
      computes them for all its steps once per chunk, so that a denoising step reads no K/V
      weight (an eighth of the decoder's weights).
    """
    scale = action_head(self.cfg).time_scale
    t_S = t_S if scale is None else t_S.astype(jnp.float32) * scale
    time = time_embedding(t_S, self.cfg.denoiser.width)[:, None, :]
    kv = tuple(
      layer.cross_attn.project_kv(time + self.memory_pos[None, -1:]) for layer in self.layers
    )
    if not self.cfg.object_branch:
      return Cache(kv, None)
    return Cache(
      kv,
      tuple(
        layer.cross_attn.project_control_kv(time + self.control_pos[None, -1:])
        for layer in self.layers
      ),
    )

  def __call__(
    self,
    x_BxAxE: Float[jax.Array, "B A E"],
    t_B: Real[jax.Array, " B"],
    cache: Cache,
    *,
    rng: Key[jax.Array, ""] | Key[jax.Array, " B"] | None = None,
    time_kv: Cache | None = None,
  ) -> Float32[jax.Array, "B A E"]:
    """Predicts the noise in x_t (diffusion) or its velocity (flow) at the head's times t_B [B],
    given the cached memory keys/values. -> float32 [B, A, E].

    `time_kv` is this step's `time_kv` (leaves [B or 1, 1, H, K]), when the caller has it.
    """
    b, a = x_BxAxE.shape[:2]
    time = self.time_kv(t_B) if time_kv is None else time_kv
    x = self._embed_dropout(self.action_in(x_BxAxE) + self.action_pos[None, :a], _fold(rng, 0))
    self_mask = (
      jnp.tril(jnp.ones((a, a), bool)) if self.cfg.denoiser.causal_self_attention else None
    )
    for i, layer in enumerate(self.layers):
      memory = _kv_parts(cache.memory[i], time.memory[i], b)
      control = None if cache.control is None else _kv_parts(cache.control[i], time.control[i], b)
      x = remat.call(
        layer,
        self.cfg.remat,
        x,
        memory=memory,
        control=control,
        self_mask_AxA=self_mask,
        rng=_fold(rng, i + 1),
      )
    return self.head(self.norm_out(x)).astype(jnp.float32)

  def loss(
    self,
    x0_BxAxE: Float[jax.Array, "B A E"],
    is_pad_BxA: Bool[jax.Array, "B A"],
    memory_BxMxD: Float[jax.Array, "B M D"],
    control_BxCxD: Float[jax.Array, "B C D"] | None = None,
    rng: Key[jax.Array, ""] | Key[jax.Array, " B"] | None = None,
    prefix: prefix_training.PrefixTraining | None = None,
  ) -> Float32[jax.Array, ""]:
    """The head's loss given the memory tokens (DDPM's epsilon or flow matching's velocity
    regression), averaged over non-padded actions.

    Args:
      x0_BxAxE: clean (normalized) actions.
      is_pad_BxA: True where an action is padding (left out of the mean).
      memory_BxMxD, control_BxCxD: memory tokens without the time token (control may be None).
      rng: noise, timesteps and dropout: one key per sample [B] (keys.py), or one key,
        which stands for keys.per_sample(rng, B).
      prefix: training-time real-time chunking (models/prefix_training.py): each sample's first
        d actions stay clean in x_t and out of the mean. None: every action is noised.
    Returns:
      The scalar loss (float32).
    """
    b = x0_BxAxE.shape[0]
    keys_B = rng if keys.is_per_sample(rng) else keys.per_sample(rng, b)
    r_drop = keys.split(keys_B, 4)[3]
    x_t, t, target, positions = self.training_example(x0_BxAxE, is_pad_BxA, keys_B, prefix)
    cache = self.encode_memory(memory_BxMxD, control_BxCxD, rng=_fold(r_drop, 0))
    prediction = self(x_t, t, cache, rng=_fold(r_drop, 1))
    return masked_mse(prediction, target, positions)

  def training_example(
    self,
    x0_BxAxE: Float[jax.Array, "B A E"],
    is_pad_BxA: Bool[jax.Array, "B A"],
    keys_B: Key[jax.Array, " B"],
    prefix: prefix_training.PrefixTraining | None = None,
  ):
    """The loss's input and target from clean actions, with `loss`'s per-sample keys [B].

    Returns:
      (x_t [B, A, E] float32, the head's time t [B], the target [B, A, E], the positions the
      loss averages over, bool [B, A]: not padding, not a given prefix). With `prefix`, x_t holds
      the clean actions at each sample's prefix positions (noise level zero, as the sampler's
      `clean` mode keeps them).
    """
    r_noise, r_perturb, r_t, _ = keys.split(keys_B, 4)
    x0_BxAxE = x0_BxAxE.astype(jnp.float32)
    x_t, t, target = action_head(self.cfg).training_example(x0_BxAxE, r_noise, r_perturb, r_t)
    if prefix is not None:
      given = prefix_training.given(prefix, keys_B, x0_BxAxE.shape[1])[..., None]
      x_t = jnp.where(given, x0_BxAxE, x_t)
    return x_t, t, target, prefix_training.loss_positions(prefix, keys_B, is_pad_BxA)


def masked_mse(prediction_BxAxE, target_BxAxE, positions_BxA) -> Float32[jax.Array, ""]:
  """The mean squared error over the actions at `positions` (bool [B, A]) and every dimension."""
  valid = positions_BxA[..., None].astype(jnp.float32)
  err = jnp.square(prediction_BxAxE - target_BxAxE) * valid
  return err.sum() / jnp.maximum(valid.sum() * target_BxAxE.shape[-1], 1.0)


def _kv_parts(static: KV, time: KV, batch: int) -> Memory:
  """Static memory K/V [B, M, H, K] and the time token's [B or 1, 1, H, K], as the two parts
  of one memory (attention.attend: no concatenation to copy and split)."""
  return Memory.of(static, KV(*(jnp.broadcast_to(t, (batch,) + t.shape[1:]) for t in time)))
