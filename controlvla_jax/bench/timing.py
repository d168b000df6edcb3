"""Wall-clock timing of jitted calls, and the matmul rate they are judged against.

Every figure is a median over repeats, after warm-up calls that compile and fill caches. The
machine's load average is recorded with each run, since a busy neighbour on 2 shared cores can
slow a measurement many times over.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def block(tree: Any) -> Any:
  return jax.block_until_ready(tree)


def median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, float]:
  """Times `fn()` (which must block on its result).

  Returns:
    {'ms': median wall time, 'min_ms', 'max_ms', 'n', 'cpu_ms': median CPU time of this process
    (all threads)}. CPU time barely moves when another process takes the cores, so it is the
    steadier figure for comparing two versions of the same program on a shared machine.
  """
  for _ in range(warmup):
    fn()
  times, cpu = [], []
  for _ in range(repeats):
    start, start_cpu = time.perf_counter(), time.process_time()
    fn()
    times.append((time.perf_counter() - start) * 1e3)
    cpu.append((time.process_time() - start_cpu) * 1e3)
  return {
    "ms": statistics.median(times),
    "min_ms": min(times),
    "max_ms": max(times),
    "n": repeats,
    "cpu_ms": statistics.median(cpu),
  }


class TrainSteps:
  """Calling it runs one train step on the state the previous call returned, and blocks on the
  metrics: a donating step consumes its input state, so each call must take the last output.
  `.state` is the latest state."""

  def __init__(self, step_fn, state, batch):
    self.step_fn, self.state, self.batch = step_fn, state, batch

  def __call__(self) -> None:
    self.state, metrics = self.step_fn(self.state, self.batch)
    block(metrics)


def time_train_steps(step_fn, state, batch, repeats: int, warmup: int = 1) -> tuple[dict, Any]:
  """Times a donating train step, threading the state through. -> (timing, final state)."""
  steps = TrainSteps(step_fn, state, batch)
  return median_ms(steps, repeats, warmup), steps.state


def matmul_rate(n: int = 2048, dtype=jnp.float32, repeats: int = 20) -> dict[str, float]:
  """GFLOP/s of an n x n x n matmul through JAX (the rate FLOP utilization divides by)."""
  k1, k2 = jax.random.split(jax.random.key(0))
  a, b = jax.random.normal(k1, (n, n), dtype), jax.random.normal(k2, (n, n), dtype)
  f = jax.jit(jnp.matmul)
  t = median_ms(lambda: block(f(a, b)), repeats, warmup=3)
  return {
    "gflops": 2 * n**3 / (t["ms"] * 1e-3) / 1e9,
    "ms": t["ms"],
    "n": n,
    "dtype": jnp.dtype(dtype).name,
  }


def load_average() -> float:
  """1-minute load average (the machine is shared: compare it with the core count)."""
  return os.getloadavg()[0]


def read_bandwidth(mb: int = 256, repeats: int = 10) -> dict[str, float]:
  """GB/s of a jitted sum over `mb` MB of f32: the rate weights stream from memory at."""
  x = jnp.ones((mb * 2**20 // 4,), jnp.float32)
  f = jax.jit(jnp.sum)
  t = median_ms(lambda: block(f(x)), repeats, warmup=2)
  return {"gbs": x.nbytes / (t["ms"] * 1e-3) / 1e9, "ms": t["ms"], "mb": mb}
