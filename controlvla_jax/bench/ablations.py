"""The model code as it was before each speed change, to measure old vs new side by side.

Each entry of `VARIANTS` names a change recorded in BENCHMARKS.md ("what was tried") and holds
a context manager that puts the previous implementation back while it is open. Programs are
traced inside it, so a step jitted there runs the old code; everything else is unchanged.
`compare(...)` times old and new train steps alternately, in one process.
"""

from __future__ import annotations

import contextlib
import statistics
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
import optax

from controlvla_jax.bench import tasks, timing
from controlvla_jax.models import attention, denoiser, diffusion, policy
from controlvla_jax.training import optimizer


def bernoulli_dropout(x: jax.Array, rate: float, rng: jax.Array | None) -> jax.Array:
  """The first `attention.dropout`: threefry bits for every element."""
  if rng is None or rate == 0.0:
    return x
  keep = jax.random.bernoulli(rng, 1.0 - rate, x.shape)
  return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


def stepwise_time_chunk(denoiser_, memory_BxMxD, control_BxCxD, noise_BxAxE):
  """The first sampler: the time token's keys/values projected again at every step."""
  cache = denoiser_.encode_memory(memory_BxMxD, control_BxCxD)
  b = noise_BxAxE.shape[0]
  eps_fn = lambda x, t, i: denoiser_(x, jnp.full((b,), t), cache)
  return diffusion.ddim_sample(eps_fn, noise_BxAxE, denoiser_.cfg.diffusion)


def concatenated_kv(kv_static, kv_time, batch: int):
  """The first memory + time keys/values: one concatenated set (copied, its gradient split)."""
  return attention.Memory.of(
    attention.KV(
      *(
        jnp.concatenate([s, jnp.broadcast_to(t, (batch,) + t.shape[1:])], axis=1)
        for s, t in zip(kv_static, kv_time, strict=True)
      )
    )
  )


@contextlib.contextmanager
def _patched(module, name: str, value) -> Iterator[None]:
  old = getattr(module, name)
  setattr(module, name, value)
  try:
    yield
  finally:
    setattr(module, name, old)


VARIANTS: dict[str, Callable[[], contextlib.AbstractContextManager]] = {
  "threefry dropout": lambda: _patched(attention, "dropout", bernoulli_dropout),
  "time K/V every step": lambda: _patched(policy, "sample_chunk", stepwise_time_chunk),
  "concatenated K/V": lambda: _patched(denoiser, "_kv_parts", concatenated_kv),
  "optax clip": lambda: _patched(optimizer, "clip_by_global_norm", optax.clip_by_global_norm),
}


def compare(variant: str, cfg, batch: int, memory: int, rounds: int = 3, repeats: int = 3) -> dict:
  """Median train-step wall and CPU ms of the old (variant on) and the new code, alternating."""
  with VARIANTS[variant]():
    old = tasks.denoiser_train_task(cfg, batch, memory)
    old.step_fn = old.step_fn.lower(old.state, old.batch).compile()
  new = tasks.denoiser_train_task(cfg, batch, memory)
  new.step_fn = new.step_fn.lower(new.state, new.batch).compile()
  wall, cpu = {"old": [], "new": []}, {"old": [], "new": []}
  for _ in range(rounds):
    for name, task in (("old", old), ("new", new)):
      t, task.state = timing.time_train_steps(task.step_fn, task.state, task.batch, repeats)
      wall[name].append(t["ms"])
      cpu[name].append(t["cpu_ms"])
  med = lambda d: {k: round(statistics.median(v), 1) for k, v in d.items()}
  return {
    "variant": variant,
    "wall_ms": med(wall),
    "cpu_ms": med(cpu),
    "wall_all": wall,
    "cpu_all": cpu,
    "load": timing.load_average(),
  }


def compare_sampling(variant: str, cfg, memory: int, rounds: int = 3, repeats: int = 10) -> dict:
  """Median batch-1 DDIM chunk ms of the old (variant on) and the new sampler, alternating."""
  with VARIANTS[variant]():
    old_chunk, _, (state, mem, noise, _, _) = tasks.denoiser_sampler(cfg, memory)
    old = old_chunk.lower(state, mem, noise).compile()
  new_chunk, _, _ = tasks.denoiser_sampler(cfg, memory)
  new = new_chunk.lower(state, mem, noise).compile()
  wall, cpu = {"old": [], "new": []}, {"old": [], "new": []}
  for _ in range(rounds):
    for name, fn in (("old", old), ("new", new)):
      t = timing.median_ms(lambda fn=fn: timing.block(fn(state, mem, noise)), repeats, warmup=2)
      wall[name].append(t["ms"])
      cpu[name].append(t["cpu_ms"])
  med = lambda d: {k: round(statistics.median(v), 2) for k, v in d.items()}
  same = bool(jnp.allclose(old(state, mem, noise), new(state, mem, noise), atol=1e-5))
  return {
    "variant": variant,
    "memory_tokens": memory + 1,
    "chunk_wall_ms": med(wall),
    "chunk_cpu_ms": med(cpu),
    "same_actions": same,
    "load": timing.load_average(),
  }
