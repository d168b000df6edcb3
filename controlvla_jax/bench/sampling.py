"""Batch-1 sampling: one DDIM chunk (memory keys/values once, then every step) and one step.

Floors: the FLOPs of the call at the matmul rate, and the bytes of the weights a step must read
(each denoising step reads every weight of the decoder once) at the measured read bandwidth.
At batch 1 the second one binds: a step is 16 action tokens, too few to reuse a weight often.
"""

from __future__ import annotations

import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.bench import flops, tasks, timing
from controlvla_jax.models.config import PolicyConfig


def step_weight_bytes(cfg: PolicyConfig) -> int:
  """f32 bytes of the weights one denoising step reads: all of the decoder but its position
  tables and the cross-attention K/V projections (the chunk computes every K/V once)."""
  from controlvla_jax.models import denoiser

  abstract = nnx_utils.abstract(lambda key: denoiser.Denoiser(cfg, rngs=nnx.Rngs(params=key)))
  total = 0
  for path, v in nnx.to_flat_state(nnx.state(abstract, nnx.Param)):
    names = [str(k) for k in path]
    if names[-1] in ("memory_pos", "control_pos") or (
      "cross_attn" in names and names[-2] in ("key", "value", "key_z", "value_z")
    ):
      continue
    total += int(np.prod(v.shape)) * np.dtype(v.dtype).itemsize
  return total


def denoiser(cfg: PolicyConfig, memory: int, repeats: int, bandwidth_gbs: float, name: str) -> dict:
  rate = timing.matmul_rate()
  chunk, step, (state, mem, noise, cache, time_kv) = tasks.denoiser_sampler(cfg, memory)
  c = timing.median_ms(lambda: timing.block(chunk(state, mem, noise)), repeats, warmup=2)
  s = timing.median_ms(
    lambda: timing.block(step(state, cache, time_kv, noise)), 3 * repeats, warmup=3
  )
  step_flops = flops.denoiser_step(cfg, 1, memory, time_kv=False)
  weights = step_weight_bytes(cfg)
  return {
    "name": name,
    "memory_tokens": memory + 1,
    "chunk_ms": c["ms"],
    "step_ms": s["ms"],
    "steps": cfg.diffusion.inference_steps,
    "step_gflop": step_flops / 1e9,
    "chunk_gflop": flops.ddim_chunk(cfg, 1, memory) / 1e9,
    "step_flop_floor_ms": step_flops / (rate["gflops"] * 1e9) * 1e3,
    "step_weight_mb": weights / 1e6,
    "step_byte_floor_ms": weights / (bandwidth_gbs * 1e9) * 1e3,
    "matmul_gflops": rate["gflops"],
    "load": timing.load_average(),
  }


def policy(cfg: PolicyConfig, repeats: int, name: str) -> dict:
  """The whole policy's `sample_actions` (two ViT frames, then the chunk)."""
  rate = timing.matmul_rate()
  fn, args = tasks.policy_sampler(cfg)
  c = timing.median_ms(lambda: timing.block(fn(*args)), repeats, warmup=2)
  total = flops.ddim_chunk(cfg, 1, cfg.memory_length - 1, encoders=True)
  return {
    "name": name,
    "memory_tokens": cfg.memory_length,
    "chunk_ms": c["ms"],
    "chunk_gflop": total / 1e9,
    "chunk_flop_floor_ms": total / (rate["gflops"] * 1e9) * 1e3,
    "matmul_gflops": rate["gflops"],
    "load": timing.load_average(),
  }
