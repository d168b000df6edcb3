"""`controlvla bench --device`: the accelerator figures, each figure in its own process.

  controlvla bench --device --json benchmarks/bench_gpu.json     # benchmarks/device.sh runs it

Finds the accelerator (jax.devices()[0]) and names it and the peak bf16 rate MFU is judged
against (PEAKS: the vendor's dense figure; the measured 8192^3 bf16 matmul rate is reported
beside it). Figures, in priority order, each in a subprocess so its peak memory is its own and
a failure (a kernel cuDNN refuses, an out-of-memory) costs only that figure; whatever would
start after `budget_s` is skipped and says so:
  train   the paper policy with its object branch, one fine-tuning step at batch 64 (full mode,
          bf16, attention auto = cuDNN flash attention), then the variants: einsum attention,
          f32, remat, branch modes, grad_accum. Step ms, samples/s, MFU (FLOPs counted from the
          shapes, bench/flops.py, for the mode: a frozen ViT runs forward only), peak bytes in
          use, and XLA's compiled memory analysis
  chunk   batch-1 `sample_actions` of the paper policy (2 ViT-B/16 frames + object branch +
          DDIM-16) in bf16 and f32: median and p90 ms
  server  one client against `controlvla serve` (bf16) on loopback: round trip and the jitted
          call (benchmarks/serve_latency.py)
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time

# Dense bf16 peaks (TFLOP/s, no sparsity) by device_kind substring, first match wins.
PEAKS = (
  ("H200", 989.4),
  ("H100 PCIe", 756.0),
  ("H100 NVL", 835.0),
  ("H100", 989.4),
  ("A100", 312.0),
  ("L40S", 362.0),
  ("L4", 121.0),
  ("A10", 125.0),
  ("TPU v6", 918.0),
  ("TPU v5 lite", 197.0),
  ("TPU v5e", 197.0),
  ("TPU v5", 459.0),
  ("TPU v4", 275.0),
)
BATCH = 64


def peak_tflops(device_kind: str) -> tuple[str, float | None]:
  for key, tflops in PEAKS:
    if key.lower() in device_kind.lower():
      return key, tflops
  return "unknown", None


@dataclasses.dataclass(frozen=True)
class Train:
  name: str
  dtype: str = "bfloat16"
  attention: str = "auto"
  remat: str = "none"
  mode: str = "full"
  accum: int = 1


TRAINS = (
  Train("paper policy, full, bf16, attention auto"),
  Train("paper policy, full, bf16, attention einsum", attention="einsum"),
  Train("paper policy, full, f32", dtype="float32"),
  Train("paper policy, full, bf16, remat full", remat="full"),
  Train("paper policy, branch_denoiser, bf16", mode="branch_denoiser"),
  Train("paper policy, branch, bf16", mode="branch"),
  Train("paper policy, full, bf16, grad_accum 4", accum=4),
)
PLAN = (
  ("device", None),
  ("train", 0),
  ("chunk", "bfloat16"),
  ("server", "bfloat16"),
  ("chunk", "float32"),
  *(("train", i) for i in range(1, len(TRAINS))),
)


def _peak_bytes() -> int | None:
  import jax

  stats = jax.devices()[0].memory_stats() or {}
  return stats.get("peak_bytes_in_use")


def device_figure() -> dict:
  """The card, its peak, and an 8192^3 bf16 matmul's measured rate."""
  import jax
  import jax.numpy as jnp

  from controlvla_jax.bench import timing

  d = jax.devices()[0]
  key, peak = peak_tflops(d.device_kind)
  n = 8192 if d.platform != "cpu" else 1024
  a = jax.random.normal(jax.random.key(0), (n, n), jnp.bfloat16)
  f = jax.jit(lambda x: x @ x)
  t = timing.median_ms(lambda: timing.block(f(a)), 20, warmup=3)
  return {
    "device_kind": d.device_kind,
    "platform": d.platform,
    "devices": len(jax.devices()),
    "peak_key": key,
    "peak_bf16_tflops": peak,
    "jax": jax.__version__,
    "matmul_bf16_tflops": 2 * n**3 / (t["ms"] * 1e-3) / 1e12,
    "matmul_n": n,
  }


def train_figure(t: Train, size: str = "paper", batch: int = BATCH, steps: int = 10) -> dict:
  import jax

  from controlvla_jax.bench import flops, memory_table, timing
  from controlvla_jax.models import config as mc
  from controlvla_jax.training import sharding, state as state_lib, step as step_lib

  model = mc.VARIANTS[size](compute_dtype=t.dtype, attention=t.attention, remat=t.remat)
  cfg = memory_table.experiment(
    memory_table.Variant(t.mode, t.dtype, t.remat, t.accum), batch, model
  )
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = state_lib.init_state(setup, state_lib.init_params(cfg, setup))
  batch_ = jax.device_put(cfg.model.fake_batch(batch), sharding.batch_sharding(setup.mesh))
  start = time.perf_counter()
  compiled = step_lib.jit_train_step(cfg, setup).lower(state, batch_).compile()
  compile_s = time.perf_counter() - start
  m = compiled.memory_analysis()
  _, state = timing.time_train_steps(compiled, state, batch_, 1, warmup=2)
  times, state = timing.time_train_steps(compiled, state, batch_, steps, warmup=0)
  step_flops = flops.policy_train_mode(cfg.model, batch, t.mode)
  _, peak = peak_tflops(jax.devices()[0].device_kind)
  achieved = step_flops / (times["ms"] * 1e-3) / 1e12
  return {
    **dataclasses.asdict(t),
    "size": size,
    "batch": batch,
    "step_ms": times["ms"],
    "step_ms_min": times["min_ms"],
    "samples_per_s": batch / (times["ms"] * 1e-3),
    "tflop_per_step": step_flops / 1e12,
    "tflops": achieved,
    "mfu": achieved / peak if peak else None,
    "peak_bytes_in_use": _peak_bytes(),
    "compiled_temp_bytes": m.temp_size_in_bytes,
    "compiled_peak_bytes": m.argument_size_in_bytes
    + m.output_size_in_bytes
    - m.alias_size_in_bytes
    + m.temp_size_in_bytes,
    "compile_s": compile_s,
  }


def chunk_figure(dtype: str, size: str = "paper", calls: int = 30) -> dict:
  import numpy as np

  from controlvla_jax.bench import tasks, timing
  from controlvla_jax.models import config as mc

  fn, args = tasks.policy_sampler(mc.VARIANTS[size](compute_dtype=dtype).with_object_branch())
  for _ in range(3):
    timing.block(fn(*args))
  times = []
  for _ in range(calls):
    start = time.perf_counter()
    timing.block(fn(*args))
    times.append((time.perf_counter() - start) * 1e3)
  return {
    "dtype": dtype,
    "size": size,
    "chunk_ms": statistics.median(times),
    "chunk_ms_p90": float(np.percentile(times, 90)),
    "calls": calls,
    "peak_bytes_in_use": _peak_bytes(),
  }


def server_figure(dtype: str, size: str = "paper", requests: int = 30) -> dict:
  from controlvla_jax.bench import serving

  r = serving.measure(size, requests, None, True, serve_args=("--compute-dtype", dtype))
  return {"dtype": dtype, "size": size, **r}


def figure(kind: str, arg, size: str = "paper", batch: int = BATCH) -> dict:
  if kind == "device":
    return device_figure()
  if kind == "train":
    return train_figure(TRAINS[int(arg)], size, batch)
  if kind == "chunk":
    return chunk_figure(arg, size)
  if kind == "server":
    return server_figure(arg, size)
  raise ValueError(kind)


def run(
  budget_s: float = 500.0,
  per_figure_s: float = 240.0,
  log=print,
  size: str = "paper",
  batch: int = BATCH,
) -> dict:
  """Every figure of PLAN in its own process, as long as the budget lasts."""
  start, out = time.perf_counter(), {"figures": [], "budget_s": budget_s, "size": size}
  env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}  # the server shares the card
  for kind, arg in PLAN:
    left = budget_s - (time.perf_counter() - start)
    entry = {"kind": kind, "arg": arg, **({"name": TRAINS[arg].name} if kind == "train" else {})}
    if left < 30:
      out["figures"].append({**entry, "skipped": f"the {budget_s:.0f} s budget was spent"})
      log(f"{kind} {arg}: skipped (budget)")
      continue
    code = (
      "import json, sys; from controlvla_jax.bench import device; "
      f"print('RESULT', json.dumps(device.figure({kind!r}, {arg!r}, {size!r}, {batch})))"
    )
    try:
      proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        timeout=min(per_figure_s, left),
      )
      lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
      if lines:
        entry.update(json.loads(lines[-1][len("RESULT ") :]))
      else:
        entry["error"] = (proc.stderr or proc.stdout)[-1500:]
    except subprocess.TimeoutExpired:
      entry["error"] = f"timed out after {min(per_figure_s, left):.0f} s"
    entry["wall_s"] = time.perf_counter() - start
    out["figures"].append(entry)
    log(f"{kind} {arg}: " + (entry.get("error", "").splitlines()[-1:] or ["ok"])[0][:200])
  out["wall_s"] = time.perf_counter() - start
  return out


def table(results: dict) -> str:
  """The accelerator section of BENCHMARKS.md."""
  figs = results["figures"]
  dev = next((f for f in figs if f["kind"] == "device" and "device_kind" in f), {})
  gb = lambda b: "-" if b is None else f"{b / 1e9:.1f} GB"
  lines = [
    f"device: {dev.get('device_kind', '?')} x{dev.get('devices', '?')}; peak bf16 used for "
    f"MFU: {dev.get('peak_bf16_tflops')} TFLOP/s ({dev.get('peak_key')}, dense); measured "
    f"{dev.get('matmul_n')}^3 bf16 matmul {dev.get('matmul_bf16_tflops', 0):.0f} TFLOP/s; "
    f"jax {dev.get('jax')}",
    "",
    "| figure | step / latency | samples/s | MFU | peak memory (in use / compiled) |",
    "|---|---|---|---|---|",
  ]
  size = f"{results.get('size', 'paper')} policy"  # the names in TRAINS say "paper policy"
  for f in figs:
    if "error" in f or "skipped" in f:
      why = f.get("skipped") or "failed: " + (f["error"].strip().splitlines() or ["?"])[-1][:120]
      name = str(f.get("name", f["arg"])).replace("paper policy", size)
      lines.append(f"| {f['kind']} {name} | {why} | | | |")
    elif f["kind"] == "train":
      mfu = "-" if f["mfu"] is None else f"{f['mfu']:.0%}"
      name = f["name"].replace("paper policy", f"{f['size']} policy")
      lines.append(
        f"| train {name} (batch {f['batch']}) | {f['step_ms']:.1f} ms | "
        f"{f['samples_per_s']:.0f} | {mfu} | {gb(f['peak_bytes_in_use'])} / "
        f"{gb(f['compiled_peak_bytes'])} |"
      )
    elif f["kind"] == "chunk":
      lines.append(
        f"| chunk, batch 1, {f['size']} policy {f['dtype']} (2 frames + DDIM-16) | "
        f"{f['chunk_ms']:.1f} ms (p90 {f['chunk_ms_p90']:.1f}) | | | "
        f"{gb(f['peak_bytes_in_use'])} |"
      )
    elif f["kind"] == "server":
      lines.append(
        f"| server round trip, {f['size']} {f['dtype']}, 1 client, loopback | "
        f"{f['round_trip']:.1f} ms (jitted call {f['infer']:.1f}) | | | |"
      )
  return "\n".join(lines)
