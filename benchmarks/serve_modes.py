"""The serving policy's call time per prefix mode and batch size (no network), random weights.

  python benchmarks/serve_modes.py                       # tiny and sim, batch 1, 2, 4, 8
  python benchmarks/serve_modes.py --configs paper --batch-sizes 1,4 --repeats 5

For every (config, mode, batch size): the median wall time of `ServingPolicy.infer_many` over
`repeats` calls after one compiling call, and the time per request. Modes: no prefix, a hard
prefix of T_a / 2 actions, a soft one (the same prefix, half of it frozen).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from controlvla_jax.models import policy as policy_lib
from controlvla_jax.models.config import VARIANTS
from controlvla_jax.serving import policy as serving_policy, prefix as prefix_lib, sampler


def observation(cfg) -> dict:
  fake = cfg.fake_obs()
  pose = np.zeros((cfg.obs_horizon, 10), np.float32)
  pose[:, [3, 7]] = 1.0
  return {"image": np.asarray(fake.image[0]), "proprio": pose, "instruction": "pick the cube"}


def measure(name: str, sizes: tuple[int, ...], repeats: int) -> list[dict]:
  cfg = VARIANTS[name]()
  policy = serving_policy.ServingPolicy(
    cfg,
    policy_lib.create(cfg, jax.random.key(0)),
    serving_policy.identity_norm_stats(cfg),
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
    batch_sizes=sizes,
  )
  half = cfg.action_horizon // 2
  prefix = 0.1 * np.ones((half, cfg.action_dim), np.float32)
  rows = []
  for mode in sampler.MODES:
    spec = (
      None
      if mode is None
      else prefix_lib.PrefixRequest(prefix, mode, half if mode == "hard" else half // 2)
    )
    inputs = policy.prepare(observation(cfg), spec)
    for size in sizes:
      policy.infer_many([inputs] * size, list(range(size)))  # compiles
      times = []
      for r in range(repeats):
        start = time.perf_counter()
        policy.infer_many([inputs] * size, [r] * size)
        times.append((time.perf_counter() - start) * 1e3)
      ms = float(np.median(times))
      rows.append(
        {
          "config": name,
          "mode": mode or "none",
          "batch": size,
          "call_ms": ms,
          "per_request_ms": ms / size,
        }
      )
      print(
        f"{name:6s} {mode or 'none':5s} batch {size}: {ms:8.1f} ms per call, "
        f"{ms / size:7.1f} ms per request",
        flush=True,
      )
  return rows


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--configs", default="tiny,sim")
  parser.add_argument("--batch-sizes", default="1,2,4,8")
  parser.add_argument("--repeats", type=int, default=20)
  args = parser.parse_args()
  print(
    f"load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} CPUs, {jax.devices()[0].platform}"
  )
  sizes = tuple(int(n) for n in args.batch_sizes.split(","))
  for name in args.configs.split(","):
    measure(name, sizes, args.repeats)
  print(f"load average {os.getloadavg()[0]:.1f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
