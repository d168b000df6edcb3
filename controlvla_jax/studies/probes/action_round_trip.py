"""The action round trip on several Meta-World tasks: expert demos, converted into the training
representation and executed back through the evaluation's path (sim/replay.py), per variant of
that path. Prints a markdown table and writes JSON lines.

  python -m controlvla_jax.studies.probes.action_round_trip \
      --tasks bin-picking-v3,pick-place-v3 --demos 10 \
      --out docs/results/action_round_trip.jsonl
"""

from __future__ import annotations

import argparse
import json
import pathlib

# (target, offset, count, normalization): the old path first, then one change at a time.
VARIANTS = (
  ("observed", 3, 5, "quantile"),
  ("commanded", 3, 5, "quantile"),
  ("observed", 0, 8, "minmax"),
  ("commanded", 0, 8, "quantile"),
  ("commanded", 0, 8, "minmax"),
  ("commanded", 0, 16, "minmax"),
  ("commanded", 1, 8, "minmax"),
)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--tasks", default="bin-picking-v3,pick-place-v3,hand-insert-v3")
  parser.add_argument("--demos", type=int, default=10)
  parser.add_argument("--out", default=None, help="JSON lines file to append to")
  args = parser.parse_args(argv)
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax.sim import env as env_lib, expert, replay

  rows = []
  for task in args.tasks.split(","):
    with env_lib.MetaWorldEnv(task, render=()) as env:
      demos = [expert.run_expert(env, seed) for seed in range(args.demos)]
      env.max_steps = min(int(2.5 * max(d.length for d in demos)), 500)
      for target, offset, count, norm in VARIANTS:
        res = replay.replay(
          env, demos, action_target=target, offset=offset, count=count, normalization=norm
        )
        rows.append(
          {
            "task": task,
            "target": target,
            "offset": offset,
            "count": count,
            "normalization": norm,
            "demos": len(demos),
            "expert": sum(r.expert_success for r in res),
            "replay": sum(r.replay_success for r in res),
          }
        )
        print(json.dumps(rows[-1]), flush=True)
  if args.out:
    with pathlib.Path(args.out).open("a") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)
  print(table(rows))


def table(rows: list[dict]) -> str:
  """Replay successes per variant (rows) and task (columns), and the expert's own."""
  tasks = list(dict.fromkeys(r["task"] for r in rows))
  key = lambda r: (r["target"], r["offset"], r["count"], r["normalization"])  # noqa: E731
  cell = {(r["task"], key(r)): f"{r['replay']}/{r['demos']}" for r in rows}
  lines = [
    "| targets | offset | count | normalization | " + " | ".join(tasks) + " |",
    "|" + " --- |" * (4 + len(tasks)),
  ]
  for variant in dict.fromkeys(map(key, rows)):
    lines.append(
      "| "
      + " | ".join(map(str, variant))
      + " | "
      + " | ".join(cell.get((t, variant), "-") for t in tasks)
      + " |"
    )
  expert = {r["task"]: f"{r['expert']}/{r['demos']}" for r in rows}
  lines.append("| the expert itself | | | | " + " | ".join(expert[t] for t in tasks) + " |")
  return "\n".join(lines)


if __name__ == "__main__":
  main()
