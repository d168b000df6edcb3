"""Runs the figures of `controlvla bench` in order and gathers them into one results dict."""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable

from controlvla_jax.bench import sampling, state_bytes, timing, training
from controlvla_jax.models import config as mc
from controlvla_jax.provenance import machine

PAPER_BATCH = 64  # the reference's batch
POLICY_BATCH = 8  # the whole policy with ViT-B/16 is ~1 minute a step at 64 on 2 cores
SHORT_MEMORY = 2  # the reference's memory without time: 2 observation tokens (+ time = 3)
LONG_MEMORY = 395  # ControlVLA's without time: 2 x 197 image tokens + text (+ time = 396)


@dataclasses.dataclass(frozen=True)
class Options:
  quick: bool = False  # tiny figures only: a smoke run of a minute or so
  repeats: int = 5  # timed repeats of each training step (the median is reported)
  reference_python: str | None = None  # a Python with torch: time the reference in this run
  only: tuple[str, ...] = ()  # figure groups to run (train, sampling, pipeline, serving, memory,
  # sim: the simulation policy's; heads, the flow-vs-DDIM chunk latency, only when named)
  log: Callable[[str], None] = print


def _wants(opts: Options, group: str) -> bool:
  return not opts.only or group in opts.only


def train_figures(opts: Options, log) -> list[dict]:
  tiny, paper = mc.tiny(), mc.paper()
  runs = [
    (
      "tiny denoiser",
      lambda: training.denoiser(tiny, PAPER_BATCH, SHORT_MEMORY, opts.repeats, "tiny denoiser"),
    ),
    ("tiny policy", lambda: training.policy(tiny, PAPER_BATCH, opts.repeats, "tiny policy")),
  ]
  if not opts.quick:
    runs += [
      (
        "paper denoiser, 3-token memory",
        lambda: training.denoiser(
          paper, PAPER_BATCH, SHORT_MEMORY, opts.repeats, "paper denoiser, 3-token memory"
        ),
      ),
      (
        "paper denoiser, 396-token memory",
        lambda: training.denoiser(
          paper,
          PAPER_BATCH,
          LONG_MEMORY,
          max(2, opts.repeats // 2),
          "paper denoiser, 396-token memory",
        ),
      ),
      (
        "paper policy",
        lambda: training.policy(paper, POLICY_BATCH, max(2, opts.repeats // 2), "paper policy"),
      ),
    ]
  out = []
  for name, fn in runs:
    log(f"train: {name} ...")
    out.append(fn())
    f = out[-1]
    log(
      f"  {f['step_ms']:.1f} ms/step, {f['samples_per_s']:.1f} samples/s, {f['utilization']:.0%} "
      f"of {f['matmul_gflops']:.0f} GFLOP/s (compile {f['compile_s']:.0f} s, load {f['load']:.1f})"
    )
  return out


def sampling_figures(opts: Options, bandwidth: float, log) -> list[dict]:
  tiny, paper = mc.tiny(), mc.paper()
  runs = [
    lambda: sampling.denoiser(tiny, SHORT_MEMORY, 10, bandwidth, "tiny denoiser, 3-token memory")
  ]
  if not opts.quick:
    runs += [
      lambda: sampling.denoiser(
        paper, SHORT_MEMORY, 10, bandwidth, "paper denoiser, 3-token memory"
      ),
      lambda: sampling.denoiser(
        paper, LONG_MEMORY, 10, bandwidth, "paper denoiser, 396-token memory"
      ),
      lambda: sampling.policy(paper, 5, "paper policy (ViT-B/16, 2 frames)"),
    ]
  out = []
  for fn in runs:
    out.append(fn())
    log(f"sampling: {out[-1]['name']}: chunk {out[-1]['chunk_ms']:.1f} ms")
  return out


def run(opts: Options) -> dict:
  log = opts.log
  start = time.perf_counter()
  results: dict = {
    "machine": {**machine(), "load_start": timing.load_average()},
    "quick": opts.quick,
  }
  rates = [timing.matmul_rate()]
  bandwidth = timing.read_bandwidth()
  log(
    f"matmul {rates[0]['gflops']:.0f} GFLOP/s, read bandwidth {bandwidth['gbs']:.0f} GB/s, "
    f"load {results['machine']['load_start']:.1f}"
  )
  if _wants(opts, "train") and not opts.quick:
    log("reference ...")
    from controlvla_jax.bench import reference

    results["reference"] = reference.measure(opts.reference_python, opts.repeats)
  if _wants(opts, "train"):
    results["train"] = train_figures(opts, log)
    rates += [{"gflops": f["matmul_gflops"]} for f in results["train"]]
  if _wants(opts, "sampling"):
    results["sampling"] = sampling_figures(opts, bandwidth["gbs"], log)
    results["ddim_steps"] = mc.paper().diffusion.inference_steps
  if _wants(opts, "pipeline") and not opts.quick:
    from controlvla_jax.bench import pipeline

    log("input pipeline ...")
    results["pipeline"] = pipeline.run({"tiny": mc.tiny(), "paper": mc.paper()}, PAPER_BATCH, 20)
  if _wants(opts, "serving") and not opts.quick:
    from controlvla_jax.bench import serving

    log("server round trip ...")
    results["serving"] = serving.run(["tiny", "paper"], 30)
  if _wants(opts, "sim") and not opts.quick:
    from controlvla_jax.bench import sim

    results["sim"] = sim.run(opts.repeats, bandwidth["gbs"], log)
    rates += [{"gflops": f["matmul_gflops"]} for f in results["sim"] if "step_ms" in f]
  if "heads" in opts.only:
    from controlvla_jax.bench import heads

    log("flow-10 vs DDIM-16 chunk latency ...")
    base = (mc.tiny() if opts.quick else mc.paper()).with_object_branch()
    results["heads"], results["heads_load_per_round"] = heads.measure(base, 3, opts.repeats, log)
    log(heads.table(results["heads"]))
  if _wants(opts, "memory"):
    log("optimizer state and FSDP bytes ...")
    results["optimizer"] = state_bytes.optimizer_state_bytes(
      mc.tiny() if opts.quick else mc.paper()
    )
    if not opts.quick:
      results["fsdp"] = state_bytes.fsdp_bytes("paper")
  rates.append(timing.matmul_rate())
  results["machine"].update(
    matmul={
      "gflops": statistics.median(r["gflops"] for r in rates),
      "all": [r["gflops"] for r in rates],
    },
    bandwidth=bandwidth,
    load_end=timing.load_average(),
    wall_s=time.perf_counter() - start,
  )
  return results
