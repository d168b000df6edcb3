"""Training-step figures: ms per step, samples/s, and FLOP utilization against the matmul rate.

Utilization = FLOPs counted from the shapes (flops.py) / step time / the 2048^3 matmul rate
measured just before that step (the machine is shared, so the rate is re-measured each time).
Two checks of the count are recorded beside it: the dot FLOPs of the lowered StableHLO (should
agree to well under 1%; convolutions are not parsed) and XLA's cost analysis of the executable
(all ops, so somewhat higher); its "bytes accessed" is the memory traffic BENCHMARKS.md discusses.
"""

from __future__ import annotations

import statistics
import time

from controlvla_jax.bench import flops, tasks, timing
from controlvla_jax.models.config import PolicyConfig


def measure(name: str, make_task, analytic_flops: int, batch: int, repeats: int) -> dict:
  """Builds, compiles, analyses and times one train step. -> a figure dict.

  Each timed step is paired with a matmul-rate measurement just before it, and utilization is
  the median of the per-pair ratios: the load on a shared machine changes within a figure.
  """
  start = time.perf_counter()
  task = make_task()
  lowered = task.step_fn.lower(task.state, task.batch)
  compiled = lowered.compile()
  compile_s = time.perf_counter() - start
  cost = flops.xla_cost(compiled)
  _, state = timing.time_train_steps(task.step_fn, task.state, task.batch, 1, warmup=1)
  rates, steps, cpu = [], [], []
  for _ in range(repeats):
    rates.append(timing.matmul_rate(repeats=5)["gflops"])
    t, state = timing.time_train_steps(task.step_fn, state, task.batch, 1, warmup=0)
    steps.append(t["ms"])
    cpu.append(t["cpu_ms"])
  step_ms, rate = statistics.median(steps), statistics.median(rates)
  achieved = analytic_flops / (step_ms * 1e-3) / 1e9
  utilization = statistics.median(
    analytic_flops / (s * 1e-3) / 1e9 / r for s, r in zip(steps, rates, strict=True)
  )
  return {
    "name": name,
    "batch": batch,
    "step_ms": step_ms,
    "step_ms_min": min(steps),
    "step_cpu_ms": statistics.median(cpu),
    "repeats": repeats,
    "samples_per_s": batch / (step_ms * 1e-3),
    "gflop": analytic_flops / 1e9,
    "xla_gflop": cost.get("flops", 0.0) / 1e9,
    "hlo_dot_gflop": flops.stablehlo_dot_flops(lowered.as_text()) / 1e9,
    "xla_gb_accessed": cost.get("bytes accessed", 0.0) / 1e9,
    "gflops": achieved,
    "matmul_gflops": rate,
    "matmul_gflops_all": rates,
    "utilization": utilization,
    "floor_ms": analytic_flops / (rate * 1e9) * 1e3,
    "compile_s": compile_s,
    "load": timing.load_average(),
  }


def denoiser(cfg: PolicyConfig, batch: int, memory: int, repeats: int, name: str) -> dict:
  """The denoiser alone on `memory` random tokens (M without the time token)."""
  out = measure(
    name,
    lambda: tasks.denoiser_train_task(cfg, batch, memory),
    flops.denoiser_train(cfg, batch, memory),
    batch,
    repeats,
  )
  return {**out, "memory_tokens": memory + 1}


def policy(cfg: PolicyConfig, batch: int, repeats: int, name: str) -> dict:
  """The whole policy (ViT included), every parameter training (pre-training / full mode)."""
  out = measure(
    name,
    lambda: tasks.policy_train_task(cfg, batch),
    flops.policy_train(cfg, batch),
    batch,
    repeats,
  )
  return {**out, "memory_tokens": cfg.memory_length}
