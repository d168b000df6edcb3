"""Seeds as a batch: the simulation policy's train step for S members in one vmapped call.

  python benchmarks/sim_ensemble.py [--members 1 3] [--batch 32] [--steps 10] [--json F]

Each S builds the trainer's own setup (training/state.py) for the study's cell policy, stacks S
states of seeds 0..S-1 and S fake batches, and times `step.jit_ensemble_step` (the step
`train.ensemble` runs) after its compile; S = 1 is the vmapped step of one member, and a
"plain" row is the ordinary `jit_train_step` beside it. Reported: ms per call, member-steps/s
(S / call time) and CPU ms per call. On CPU the arms alternate round by round.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp


def build(members: int, batch: int):
  from flax import nnx

  from controlvla_jax.bench import sim, tasks
  from controlvla_jax.models import policy as policy_lib
  from controlvla_jax.training import ensemble, sharding, state as state_lib, step as step_lib

  cfg = sim.policy_config()
  exp = tasks.experiment(cfg, batch)
  setup = state_lib.build(exp, "pretrain", sharding.make_mesh(1))
  params = jax.jit(lambda k: nnx.state(policy_lib.create(cfg, k), nnx.Param))  # compiled once
  init = lambda seed: state_lib.init_state(setup, params(jax.random.key(seed)))
  if members == 0:  # the plain step
    fn = step_lib.jit_train_step(exp, setup)
    state, b = init(0), jax.tree.map(jnp.asarray, cfg.fake_batch(batch))
    return fn.lower(state, b).compile(), (state, b), ()
  states = ensemble.stack([init(s) for s in range(members)])
  b = ensemble.stack(
    [jax.tree.map(jnp.asarray, cfg.fake_batch(batch, seed=s)) for s in range(members)]
  )
  seeds = jnp.arange(members, dtype=jnp.int32)
  fn = step_lib.jit_ensemble_step(exp, setup)
  return fn.lower(states, b, seeds).compile(), (states, b), (seeds,)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--members", type=int, nargs="*", default=[1, 3])
  p.add_argument("--batch", type=int, default=32)
  p.add_argument("--steps", type=int, default=10)
  p.add_argument("--rounds", type=int, default=3)
  p.add_argument("--json", default=None)
  args = p.parse_args()
  arms = {}
  for m in [0] + args.members:
    start = time.perf_counter()
    fn, (state, b), extra = build(m, args.batch)
    arms[m] = {
      "fn": fn,
      "state": state,
      "batch": b,
      "extra": extra,
      "compile_s": time.perf_counter() - start,
      "ms": [],
      "cpu_ms": [],
    }
    print(f"members {m or 'plain'}: compiled in {arms[m]['compile_s']:.0f} s", flush=True)
  for _ in range(args.rounds):
    for a in arms.values():
      a["state"], metrics = a["fn"](a["state"], a["batch"], *a["extra"])
      jax.block_until_ready(metrics)
      t0, c0 = time.perf_counter(), time.process_time()
      for _ in range(args.steps):
        a["state"], metrics = a["fn"](a["state"], a["batch"], *a["extra"])
      jax.block_until_ready(metrics)
      a["ms"].append((time.perf_counter() - t0) * 1e3 / args.steps)
      a["cpu_ms"].append((time.process_time() - c0) * 1e3 / args.steps)
  import os

  rows = []
  for m, a in arms.items():
    ms = statistics.median(a["ms"])
    rows.append(
      {
        "name": f"sim ensemble step, {m or 1} member{'s' * (m > 1)}{'' if m else ' (plain step)'}",
        "members": m or 1,
        "batch": args.batch,
        "ms": ms,
        "cpu_ms": statistics.median(a["cpu_ms"]),
        "member_steps_per_s": (m or 1) / ms * 1e3,
        "compile_s": a["compile_s"],
        "round_ms": a["ms"],
      }
    )
    print(
      f"{rows[-1]['name']}: {ms:.1f} ms/call, CPU {rows[-1]['cpu_ms']:.1f} ms, "
      f"{rows[-1]['member_steps_per_s']:.2f} member-steps/s",
      flush=True,
    )
  result = {"device": str(jax.devices()[0]), "load": os.getloadavg()[0], "rows": rows}
  print(f"load {result['load']:.1f}, device {result['device']}")
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)


if __name__ == "__main__":
  main()
