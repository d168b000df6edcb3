"""`controlvla bench`: the speed and memory table of BENCHMARKS.md, printed and written as JSON.

  controlvla bench                      # the whole table (~10-15 minutes on 2 cores)
  controlvla bench --quick              # tiny figures only: a smoke run
  controlvla bench --reference-python ~/torch-venv/bin/python   # also time the PyTorch reference
  controlvla bench --device --json benchmarks/bench_gpu.json     # the accelerator figures
  controlvla bench --only soak --soak-clients 8 --soak-s 600     # the server under load (soak.py)

It is a script, not a test: timings depend on the machine and its load (printed with the table).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--quick", action="store_true", help="tiny figures only (about a minute)")
  parser.add_argument("--repeats", type=int, default=5, help="timed train steps per figure")
  parser.add_argument(
    "--only",
    nargs="*",
    default=[],
    choices=["train", "sampling", "pipeline", "serving", "memory", "sim", "heads", "soak"],
    help="run these figure groups only (heads: flow-10 vs DDIM-16 chunk "
    "latency, run only when named; soak: the server soak of bench/soak.py, alone)",
  )
  parser.add_argument("--soak-clients", type=int, default=8, help="with --only soak: clients")
  parser.add_argument("--soak-s", type=float, default=600.0, help="with --only soak: seconds")
  parser.add_argument(
    "--soak-window-s", type=float, default=60.0, help="with --only soak: seconds per window"
  )
  parser.add_argument(
    "--reference-python",
    default=None,
    help="a Python with torch: time the PyTorch reference in this run "
    "(default: the reference numbers quoted in BENCHMARKS.md)",
  )
  parser.add_argument(
    "--device",
    action="store_true",
    help="the accelerator figures (bench/device.py): bf16 training MFU, peak "
    "memory, batch-1 chunk and server latency; the default where JAX "
    "finds an accelerator",
  )
  parser.add_argument(
    "--budget-s",
    type=float,
    default=500.0,
    help="with --device: figures that would start later are skipped",
  )
  parser.add_argument(
    "--device-size",
    default="paper",
    choices=["tiny", "paper"],
    help="with --device: the model (tiny: a smoke run on any backend)",
  )
  parser.add_argument("--device-batch", type=int, default=64, help="with --device: batch size")
  parser.add_argument(
    "--json",
    default=None,
    help="where to write the results (default: benchmarks/bench_cpu.json, or "
    "benchmarks/bench_gpu.json for the accelerator figures)",
  )


def run(args: argparse.Namespace) -> int:
  import sys

  if "soak" in args.only:
    return run_soak(args)
  import jax

  from controlvla_jax.bench import report, suite

  log = lambda msg: print(msg, file=sys.stderr, flush=True)
  if args.device or jax.default_backend() != "cpu":
    from controlvla_jax.bench import device

    path = args.json or "benchmarks/bench_gpu.json"
    results = device.run(args.budget_s, log=log, size=args.device_size, batch=args.device_batch)
    report.write_json(results, path)
    print(device.table(results))
    print(f"results in {path}")
    return 0
  args.json = args.json or "benchmarks/bench_cpu.json"
  opts = suite.Options(
    quick=args.quick,
    repeats=args.repeats,
    only=tuple(args.only),
    reference_python=args.reference_python,
    log=log,
  )
  results = suite.run(opts)
  report.write_json(results, args.json)
  print(report.machine_lines(results))
  print()
  print(report.table(results))
  for f in results.get("train", []) + [f for f in results.get("sim", []) if "step_ms" in f]:
    print(
      f"FLOP count check, {f['name']}: analytic {f['gflop']:.3f} GFLOP, StableHLO dots "
      f"{f['hlo_dot_gflop']:.3f}, XLA cost analysis (all ops) {f['xla_gflop']:.3f}"
    )
  print(f"results in {args.json}")
  return 0


def run_soak(args: argparse.Namespace) -> int:
  """The server soak: its table, its JSON, and exit 1 when a check failed (bench/soak.py)."""
  import sys

  from controlvla_jax.bench import report, soak

  cfg = soak.SoakConfig(
    clients=args.soak_clients, duration_s=args.soak_s, window_s=args.soak_window_s
  )
  result = soak.run(cfg, log=lambda msg: print(msg, file=sys.stderr, flush=True))
  path = args.json or "benchmarks/soak_cpu.json"
  report.write_json(result, path)
  print(soak.table(result))
  for line in result["failures"]:
    print(f"FAILED: {line}")
  print(f"results in {path}")
  return 1 if result["failures"] else 0
