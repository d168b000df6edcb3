"""Trials/s of the study's main task at 1, 2 and 4 environments (one batched policy call per
round, sim/parallel.py) beside the server path with one client, on the same layouts.

  python benchmarks/sim_eval_rates.py [--run RUN_DIR] [--envs 1 2 4] [--trials 8] [--json F]

Without --run, a random-init run of the study's cell policy (bench/sim.py `random_run`): its
trials run to the 200-step limit, the slowest there are. The arms run one after another in one
process, the policy compiled first for every batch size; each records its wall and CPU time and
the load.
"""

from __future__ import annotations

import argparse
import json
import tempfile

from controlvla_jax.bench import sim


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--run", default=None)
  p.add_argument("--envs", type=int, nargs="+", default=[1, 2, 4])
  p.add_argument("--trials", type=int, default=8)
  p.add_argument("--json", default=None)
  args = p.parse_args()
  from controlvla_jax.data import rlds

  rlds.import_tf()  # before MuJoCo renders (sim/camera.py)
  run = args.run or sim.random_run(tempfile.mkdtemp(prefix="sim_eval_rates_"))
  rows = sim.eval_rates(run, tuple(args.envs), args.trials)
  print("| arm | trials/s | wall s | CPU s | policy calls | successes | steps | load |")
  print("| --- | --- | --- | --- | --- | --- | --- | --- |")
  for r in rows:
    print(
      f"| {r['name']} | {r['trials_per_s']:.3f} | {r['seconds']:.0f} | {r['cpu_s']:.0f} "
      f"| {r['policy_calls']} | {r['successes']}/{r['trials']} | {r['steps']} | {r['load']:.1f} |"
    )
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"run": run, "rows": rows}, f, indent=1)


if __name__ == "__main__":
  main()
