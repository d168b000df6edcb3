"""Does the JPEG train/serve skew matter? Paired evaluations of study runs served with their
frames as rendered (what every study arm gets) and JPEG round-tripped at the quality the demos
were written at (the training pipeline's frames, `data.serve_jpeg_quality`).

Both modes use the same layouts and, trial by trial, the same sampler noise, so a difference is
the codec's alone. At 64 px, tfds' JPEG (quality 95, 4:2:0 chroma) moves a rendered frame by 7.7
levels on average and by up to 229 at the colour edges of the bins. One JSON line per (run,
layout seed, mode) evaluation goes to --out (resumes: done lines are skipped); --report prints
the paired table from it.

  python -m controlvla_jax.studies.probes.jpeg_skew \\
      runs/sim_study/runs/bin_picking_10_controlvla_s0 \\
      runs/sim_study/runs/bin_picking_10_branch_no_pretrain_s0 --seeds 0 5 --trials 30
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import time

MODES = {"raw": 0, "jpeg": 95}


def _done(out: pathlib.Path) -> set[tuple]:
  if not out.exists():
    return set()
  rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
  return {(r["run"], r["seed"], r["mode"]) for r in rows}


def run(args) -> None:
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax.sim import evaluate

  out = pathlib.Path(args.out)
  done = _done(out)
  for run_dir in args.runs:
    for seed in args.seeds:
      for mode, quality in MODES.items():
        if (run_dir, seed, mode) in done:
          continue
        start = time.time()
        res = evaluate.evaluate(
          run_dir,
          args.task,
          args.trials,
          camera=args.camera,
          seed=seed,
          max_steps=args.max_steps,
          serve_jpeg_quality=quality,
        )
        row = {
          "run": run_dir,
          "task": args.task,
          "camera": args.camera,
          "seed": seed,
          "mode": mode,
          "serve_jpeg_quality": quality,
          "successes": res.successes,
          "trials": len(res.trials),
          "layout_seeds": [t.seed for t in res.trials],
          "noise_seeds": [t.noise_seed for t in res.trials],
          "success": [t.success for t in res.trials],
          "steps": [t.steps for t in res.trials],
          "seconds": round(time.time() - start, 1),
          "load": round(os.getloadavg()[0], 2),
        }
        with out.open("a") as f:
          f.write(json.dumps(row) + "\n")
        print(f"{run_dir} layouts of seed {seed}, {mode}: {res.successes}/{len(res.trials)}")


def report(out: pathlib.Path) -> str:
  """The paired table: per run, successes raw and round-tripped, and the discordant pairs."""
  rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
  by = {(r["run"], r["seed"], r["mode"]): r for r in rows}
  lines = [
    "| run | layouts | raw | JPEG round trip | only raw succeeds | only JPEG succeeds |",
    "| --- | --- | --- | --- | --- | --- |",
  ]
  total = {"raw": 0, "jpeg": 0, "n": 0, "raw_only": 0, "jpeg_only": 0}
  for (run_dir, seed, mode), raw in sorted(by.items()):
    if mode != "raw" or (run_dir, seed, "jpeg") not in by:
      continue
    jpeg = by[(run_dir, seed, "jpeg")]
    assert raw["layout_seeds"] == jpeg["layout_seeds"] and raw["noise_seeds"] == jpeg["noise_seeds"]
    pairs = list(zip(raw["success"], jpeg["success"], strict=True))
    raw_only = sum(a and not b for a, b in pairs)
    jpeg_only = sum(b and not a for a, b in pairs)
    n = len(pairs)
    lines.append(
      f"| {pathlib.Path(run_dir).name} | seed {seed} ({n}) | {raw['successes']}/{n} "
      f"| {jpeg['successes']}/{n} | {raw_only} | {jpeg_only} |"
    )
    for k, v in (("raw", raw["successes"]), ("jpeg", jpeg["successes"]), ("n", n)):
      total[k] += v
    total["raw_only"] += raw_only
    total["jpeg_only"] += jpeg_only
  n = total["n"]
  lines.append(
    f"| all | {n} | {total['raw']}/{n} | {total['jpeg']}/{n} | {total['raw_only']} "
    f"| {total['jpeg_only']} |"
  )
  b, c = total["raw_only"], total["jpeg_only"]
  if b + c:  # exact two-sided binomial test of the discordant pairs against 1/2
    k, m = min(b, c), b + c
    p = min(1.0, 2 * sum(math.comb(m, i) for i in range(k + 1)) / 2**m)
    lines.append(f"\nExact McNemar test on the {b + c} discordant pairs: p = {p:.2f}.")
  return "\n".join(lines)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("runs", nargs="*", help="study run directories")
  parser.add_argument("--task", default="bin-picking-v3")
  parser.add_argument("--camera", default="gripperPOV")
  parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="layout seeds")
  parser.add_argument("--trials", type=int, default=30)
  parser.add_argument("--max-steps", type=int, default=500, help="the study's cap on the task")
  parser.add_argument("--out", default="docs/results/jpeg_skew.jsonl")
  parser.add_argument("--report", action="store_true", help="only print the table")
  args = parser.parse_args(argv)
  if not args.report:
    run(args)
  print(report(pathlib.Path(args.out)))


if __name__ == "__main__":
  main()
