"""Batch-1 chunk latency of the flow head (10 Euler steps) vs the diffusion head (16 DDIM steps).

  python benchmarks/flow_latency.py                          # the paper size, ~10 minutes on 2 cores
  python benchmarks/flow_latency.py --config tiny --rounds 2 # a smoke run

What each row times and how: controlvla_jax/bench/heads.py (also `controlvla bench --only heads`).
Prints the table and the load average before and after, and writes the JSON (--json).
"""

from __future__ import annotations

import argparse
import json
import os

from controlvla_jax import provenance
from controlvla_jax.bench import heads, timing
from controlvla_jax.models import config as mc


def _loads(avg) -> str:
  return " / ".join(f"{x:.1f}" for x in avg) + " (1 / 5 / 15 min)"


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--config", default="paper", choices=sorted(mc.VARIANTS))
  parser.add_argument("--rounds", type=int, default=5, help="alternating rounds of every arm")
  parser.add_argument("--repeats", type=int, default=5, help="timed calls per arm and round")
  parser.add_argument("--json", default="benchmarks/flow_latency.json")
  args = parser.parse_args()
  base = mc.VARIANTS[args.config]().with_object_branch()
  machine = {**provenance.machine(), "load_start": os.getloadavg()}
  print(
    f"{args.config} with the object branch; {machine['backend']} ({machine['cores']} CPUs: "
    f"{machine['cpu']}); load average {_loads(machine['load_start'])}",
    flush=True,
  )
  rows, loads = heads.measure(base, args.rounds, args.repeats, log=lambda m: print(m, flush=True))
  machine.update(
    load_end=os.getloadavg(), load_per_round=loads, matmul_gflops=timing.matmul_rate()["gflops"]
  )
  print(heads.table(rows))
  print(f"load average at the end {_loads(machine['load_end'])}")
  result = {
    "config": args.config,
    "object_branch": True,
    "batch": 1,
    "rounds": args.rounds,
    "repeats": args.repeats,
    "machine": machine,
    "rows": rows,
  }
  with open(args.json, "w") as f:
    json.dump(result, f, indent=1)
  print(f"results in {args.json}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
