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
from controlvla_jax.models import (
  attention,
  conv_vision,
  denoiser,
  diffusion,
  object_encoder,
  policy,
)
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


def separate_projections(x, projections):
  """The first memory K/V and self-attention Q/K/V: one matmul per projection."""
  return [p(x) for p in projections]


def lax_conv(conv, x):
  """The first conv stem and object CNN: XLA's convolution."""
  return conv(x)


def reshape_max_pool(h):
  """The first 2x2 pooling: a max over each block of a reshape."""
  m, s, _, c = h.shape
  return h.reshape(m, s // 2, 2, s // 2, 2, c).max((2, 4))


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
  "separate projections": lambda: _patched(attention, "project_many", separate_projections),
  "lax conv": lambda: _patched(conv_vision, "conv3x3", lax_conv),
  "reshape max pool": lambda: _patched(object_encoder, "max_pool2", reshape_max_pool),
}


def compare_policy(arms: dict[str, tuple[str, ...]], cfg, batch: int, rounds=3, repeats=3) -> dict:
  """`compare` on the whole policy's train step (the simulation policy's, say) for several arms,
  each with the changes it names undone (() is today's code), timed in alternating rounds.
  Every arm starts from the same parameters and batch; its first loss is recorded too."""
  built = {}
  for name, variants in arms.items():
    with contextlib.ExitStack() as stack:
      for v in variants:
        stack.enter_context(VARIANTS[v]())
      task = tasks.policy_train_task(cfg, batch)
      task.step_fn = task.step_fn.lower(task.state, task.batch).compile()
    built[name] = task
  first_loss = {}
  for name, task in built.items():
    task.state, metrics = task.step_fn(task.state, task.batch)
    first_loss[name] = float(metrics["loss"])
  return {**_alternate(built, rounds, repeats, arms), "first_loss": first_loss}


def compare(variant: str, cfg, batch: int, memory: int, rounds: int = 3, repeats: int = 3) -> dict:
  """Median train-step wall and CPU ms of the old (variant on) and the new code, alternating."""
  with VARIANTS[variant]():
    old = tasks.denoiser_train_task(cfg, batch, memory)
    old.step_fn = old.step_fn.lower(old.state, old.batch).compile()
  new = tasks.denoiser_train_task(cfg, batch, memory)
  new.step_fn = new.step_fn.lower(new.state, new.batch).compile()
  return _alternate({"old": old, "new": new}, rounds, repeats, variant)


def _alternate(arms: dict, rounds: int, repeats: int, variant) -> dict:
  wall, cpu = {k: [] for k in arms}, {k: [] for k in arms}
  for _ in range(rounds):
    for name, task in arms.items():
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
