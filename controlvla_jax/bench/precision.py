"""f32 vs bf16 compute and the einsum vs jax.nn.dot_product_attention kernels, side by side.

  python -m controlvla_jax.bench.precision --json benchmarks/precision_cpu.json

Every variant of a figure is compiled first, then timed in alternating rounds (variant A, B,
C, D, then again), so a load that changes during the run touches every variant alike; medians
of wall and CPU ms per call, with the load of each round. Figures:
  policy train   the paper policy with its object branch, full fine-tuning step (small batch:
                 a batch-64 step takes minutes on 2 cores); attention kernels apply to the ViT
                 (the denoiser's training attention has dropout, so it stays on einsum)
  policy chunk   batch-1 sample_actions: 2 ViT-B/16 frames, object branch, DDIM-16
  denoiser train the paper denoiser alone on a 3-token memory, batch 64 (dtype only)
  denoiser chunk batch-1 DDIM-16 chunk of the denoiser on a 396-token memory (xla concatenates
                 the memory's parts, einsum attends to them apart)
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import statistics
import sys

from controlvla_jax import provenance
from controlvla_jax.bench import tasks, timing
from controlvla_jax.models import config as mc

DTYPES = ("float32", "bfloat16")
KERNELS = ("einsum", "xla")


def _compiled_steps(task) -> timing.TrainSteps:
  """The task's train step compiled ahead of time, called once (a warm-up)."""
  call = timing.TrainSteps(
    task.step_fn.lower(task.state, task.batch).compile(), task.state, task.batch
  )
  call()
  return call


def _policy_train(dtype, kernel, batch):
  cfg = mc.paper(compute_dtype=dtype, attention=kernel).with_object_branch()
  return _compiled_steps(tasks.policy_train_task(cfg, batch))


def _policy_chunk(dtype, kernel, _batch):
  fn, args = tasks.policy_sampler(
    mc.paper(compute_dtype=dtype, attention=kernel).with_object_branch()
  )
  fn = fn.lower(*args).compile()
  call = lambda: timing.block(fn(*args))
  call()
  return call


def _denoiser_train(dtype, _kernel, batch):
  return _compiled_steps(tasks.denoiser_train_task(mc.paper(compute_dtype=dtype), batch, 2))


def _denoiser_chunk(dtype, kernel, _batch):
  cfg = mc.paper(compute_dtype=dtype, attention=kernel)
  chunk, _, (state, mem, noise, _, _) = tasks.denoiser_sampler(cfg, 395)
  chunk = chunk.lower(state, mem, noise).compile()
  call = lambda: timing.block(chunk(state, mem, noise))
  call()
  return call


FIGURES = {  # name -> (builder, variants, batch, calls per round)
  "policy train": (_policy_train, list(itertools.product(DTYPES, KERNELS)), 2, 1),
  "policy chunk": (_policy_chunk, list(itertools.product(DTYPES, KERNELS)), 1, 3),
  "denoiser train": (_denoiser_train, [(d, "einsum") for d in DTYPES], 64, 1),
  "denoiser chunk": (_denoiser_chunk, list(itertools.product(DTYPES, KERNELS)), 1, 3),
}


def measure(name: str, rounds: int, log) -> dict:
  build, variants, batch, calls = FIGURES[name]
  fns = {}
  for v in variants:
    log(f"{name}: compiling {v} ...")
    fns[v] = build(*v, batch)
  wall = {v: [] for v in variants}
  cpu = {v: [] for v in variants}
  loads = []
  for _ in range(rounds):
    loads.append(timing.load_average())
    for v, fn in fns.items():
      t = timing.median_ms(fn, calls, warmup=0)
      wall[v].append(t["ms"])
      cpu[v].append(t["cpu_ms"])
  rows = [
    {
      "dtype": v[0],
      "attention": v[1],
      "wall_ms": statistics.median(wall[v]),
      "cpu_ms": statistics.median(cpu[v]),
      "wall_all": wall[v],
      "cpu_all": cpu[v],
    }
    for v in variants
  ]
  base = rows[0]
  for r in rows:
    r["vs_f32_einsum_cpu"] = r["cpu_ms"] / base["cpu_ms"]
  log(f"{name}: " + "; ".join(f"{r['dtype']}/{r['attention']} {r['wall_ms']:.1f} ms" for r in rows))
  return {"figure": name, "batch": batch, "rounds": rounds, "loads": loads, "rows": rows}


def table(results: list[dict]) -> str:
  lines = [
    "| figure | batch | compute | attention | wall ms | CPU ms | CPU vs f32 einsum |",
    "|---|---|---|---|---|---|---|",
  ]
  for f in results:
    for r in f["rows"]:
      lines.append(
        f"| {f['figure']} | {f['batch']} | {r['dtype']} | {r['attention']} | "
        f"{r['wall_ms']:.1f} | {r['cpu_ms']:.1f} | {r['vs_f32_einsum_cpu']:.2f}x |"
      )
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--figures", nargs="+", default=list(FIGURES), choices=list(FIGURES))
  parser.add_argument("--rounds", type=int, default=3)
  parser.add_argument("--json", default="benchmarks/precision_cpu.json")
  args = parser.parse_args(argv)
  log = lambda m: print(m, file=sys.stderr, flush=True)
  out = {"machine": {**provenance.machine(), "load_start": timing.load_average()}, "figures": []}
  for name in args.figures:
    out["figures"].append(measure(name, args.rounds, log))
    pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
  out["machine"]["load_end"] = timing.load_average()
  out["table"] = table(out["figures"])
  pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
  print(out["table"])
  return 0


if __name__ == "__main__":
  sys.exit(main())
