"""Load test of the policy server: concurrent clients, each sending requests back to back.

  python benchmarks/serve_load.py                          # 8 clients x 200 requests, tiny policy
  python benchmarks/serve_load.py --serve-args "--config tiny --random-init --object-branch"
  python benchmarks/serve_load.py --url ws://robot-gpu:8000/ --token "$CONTROLVLA_SERVE_TOKEN"
  python benchmarks/serve_load.py --serve-args "--config tiny --random-init --batch-sizes 1,2,4,8"

Without --url it starts `controlvla serve` in a subprocess on a free port and stops it with
SIGTERM. Prints p50/p99 round-trip latency, throughput and the mean number of requests per policy
call (the reply's timing.batch); exits 1 if any request failed.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import shlex
import sys
import time

import numpy as np

from controlvla_client import PolicyClient
from controlvla_jax.bench.serving import observation, start_server, stop_server


def client_run(
  url: str, token: str | None, requests: int, seed: int
) -> tuple[list[float], list[str], list[tuple[int, float]]]:
  """One client's round-trip latencies (ms), error messages and (batch, infer_ms) per reply."""
  latencies, errors, batches = [], [], []
  with PolicyClient(url, token=token, timeout=60) as client:
    obs = observation(client.metadata, seed)
    expected_shape = (client.metadata["action_horizon"], client.metadata["action_dim"])
    for i in range(requests):
      start = time.perf_counter()
      try:
        reply = client.infer(obs, seed=seed * requests + i)
        if reply["actions"].shape != expected_shape:
          errors.append(f"wrong action shape {reply['actions'].shape}")
        batches.append((int(reply["timing"].get("batch", 1)), reply["timing"]["infer_ms"]))
      except Exception as e:  # count every failure, whatever its kind
        errors.append(f"{type(e).__name__}: {e}")
      latencies.append((time.perf_counter() - start) * 1e3)
  return latencies, errors, batches


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--url", help="an already running server; default: start one")
  parser.add_argument("--token", default=os.environ.get("CONTROLVLA_SERVE_TOKEN"))
  parser.add_argument("--serve-args", default="--config tiny --random-init")
  parser.add_argument("--clients", type=int, default=8)
  parser.add_argument("--requests", type=int, default=200, help="per client")
  args = parser.parse_args()
  proc, url = (None, args.url) if args.url else start_server(shlex.split(args.serve_args))
  try:
    start = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(args.clients) as pool:
      results = list(
        pool.map(lambda i: client_run(url, args.token, args.requests, i), range(args.clients))
      )
    wall = time.perf_counter() - start
  finally:
    if proc is not None:
      print(f"server exit code after SIGTERM: {stop_server(proc)}")
  latencies = np.concatenate([r[0] for r in results])
  errors = [e for r in results for e in r[1]]
  batches = np.array([b for r in results for b in r[2]]).reshape(-1, 2)
  p50, p99 = np.percentile(latencies, [50, 99])
  print(
    f"{args.clients} clients x {args.requests} requests: {len(errors)} errors, "
    f"p50 {p50:.1f} ms, p99 {p99:.1f} ms, max {latencies.max():.1f} ms, "
    f"{len(latencies) / wall:.0f} requests/s, {batches[:, 0].mean():.2f} requests per policy call"
  )
  for size in np.unique(batches[:, 0]).astype(int):
    ms = batches[batches[:, 0] == size, 1]
    print(f"  replies from calls serving {size}: {len(ms)}, median infer_ms {np.median(ms):.1f}")
  for e in sorted(set(errors))[:10]:
    print("  error:", e)
  return 1 if errors else 0


if __name__ == "__main__":
  sys.exit(main())
