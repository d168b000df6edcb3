"""The delay study: success, episode length and seam smoothness per execution mode and delay.

  python -m controlvla_jax.studies.delay_study --run RUN_DIR --task button-press-topdown-v3 \\
      --out docs/results/delay_study.jsonl --plot docs/results/delay_study.png

One server of the run's policy serves the whole grid (execution mode x delay x seed, each cell
`trials` rollouts on held-out layouts through sim/delayed.py); every cell is one line of the
JSONL file, written when it finishes, so a stopped study resumes at the next cell.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from controlvla_jax.data import rlds
from controlvla_jax.sim import delayed, evaluate
from controlvla_jax.studies import plots, significance
from controlvla_jax.studies.grid import Grid


def run(
  run_dir: str,
  task: str,
  out: pathlib.Path,
  *,
  delays=(0, 2, 4, 6),
  executions=delayed.EXECUTIONS,
  seeds=(0, 1, 2),
  trials: int = 20,
  max_steps: int = 200,
  camera: str = "gripperPOV",
  prefix_mode: str = "soft",
) -> list[dict]:
  """Runs (or resumes) every cell; returns all rows of `out`."""
  rlds.import_tf()  # before any rendering in this process (see sim/camera.py)
  grid = results(out)
  done = grid.done()
  todo = [
    (e, d, s)
    for d in delays
    for e in executions
    for s in seeds
    if (label({"execution": e, "prefix_mode": prefix_mode}), d, s) not in done
  ]
  if todo:
    with evaluate.ServedRun(run_dir) as url:
      for execution, delay, seed in todo:
        res, stats = delayed.evaluate_delayed(
          run_dir,
          task,
          trials,
          execution=execution,
          delay_steps=delay,
          seed=seed,
          prefix_mode=prefix_mode,
          url=url,
          camera=camera,
          max_steps=max_steps,
          progress=False,
        )
        row = {
          "run": run_dir,
          "task": task,
          "execution": execution,
          "delay_steps": delay,
          "seed": seed,
          "prefix_mode": prefix_mode,
          "noise": "per_trial",  # trial j, query k: seed delayed.NOISE_BASE * seed + 1000 j + k
          "successes": res.successes,
          "trials": len(res.trials),
          "success": [t.success for t in res.trials],
          "trial_steps": [t.steps for t in res.trials],
          **delayed.stats_record(stats),
        }
        grid.add([row])
        print(
          f"{execution} d={delay} seed {seed}: {res.successes}/{len(res.trials)}, "
          f"{delayed.describe(stats)}",
          flush=True,
        )
  return grid.rows()


def label(row: dict) -> str:
  """The row's mode: its execution, "rtc_hard" for real-time chunking with hard prefixes."""
  return (
    "rtc_hard" if row["execution"] == "rtc" and row["prefix_mode"] == "hard" else row["execution"]
  )


def results(path: pathlib.Path) -> Grid:
  """The study's JSONL file: one line per (mode, delay, seed)."""
  return Grid(path, lambda r: (label(r), r["delay_steps"], r["seed"]))


def cells(rows: list[dict]) -> dict[tuple[str, int], dict]:
  """(mode, delay) -> pooled figures over the seeds, modes in sync, async, rtc order."""
  order = {m: i for i, m in enumerate((*delayed.EXECUTIONS, "rtc_hard"))}
  out = {}
  for key in sorted(
    {(label(r), r["delay_steps"]) for r in rows}, key=lambda k: (order[k[0]], k[1])
  ):
    rs = [r for r in rows if (label(r), r["delay_steps"]) == key]
    success = [s for r in rs for s in r["success"]]
    steps = [n for r in rs for n in r["trial_steps"]]
    won = [n for r in rs for n, s in zip(r["trial_steps"], r["success"], strict=True) if s]
    jumps = [j for r in rs for j in r["seam_jump_mm"] if j is not None]
    out[key] = {
      "k": int(sum(success)),
      "n": len(success),
      "seeds": len(rs),
      "steps": float(np.mean(steps)),
      "steps_success": float(np.mean(won)) if won else None,
      "seam_mm": float(np.mean(jumps)) if jumps else None,
      "step_mm": float(np.mean([m for r in rs for m in r["step_mm"]])),
      "held": float(np.mean([h for r in rs for h in r["held_steps"]])),
    }
  return out


def table(rows: list[dict]) -> str:
  lines = [
    "| execution | delay (steps) | success | 95% interval | episode length (all / successes) "
    "| seam jump (mm) | motion per step (mm) | held steps |",
    "| --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for (execution, delay), c in cells(rows).items():
    lo, hi = evaluate.wilson_interval(c["k"], c["n"])
    won = "-" if c["steps_success"] is None else f"{c['steps_success']:.0f}"
    seam = "-" if c["seam_mm"] is None else f"{c['seam_mm']:.2f}"
    lines.append(
      f"| {execution} | {delay} | {c['k']}/{c['n']} ({c['k'] / c['n']:.0%}) "
      f"| [{lo:.0%}, {hi:.0%}] | {c['steps']:.0f} / {won} | {seam} "
      f"| {c['step_mm']:.2f} | {c['held']:.1f} |"
    )
  return "\n".join(lines)


def comparisons(rows: list[dict], against: str = "rtc") -> str:
  """`against` vs each other mode over the delays > 0 that both ran: success by a CMH test
  stratified by (delay, seed), and the paired difference of the per-trial mean seam jump (the
  trials of a stratum share layouts and noise seeds, so trial i of one mode pairs with trial i
  of the other), with a normal 95% interval."""
  by = {(label(r), r["delay_steps"], r["seed"]): r for r in rows}
  modes = [m for m in dict.fromkeys(label(r) for r in rows) if m != against]
  lines = [
    f"| {against} vs | strata (delay, seed) | success | CMH p | seam jump difference (mm) |",
    "| --- | --- | --- | --- | --- |",
  ]
  for mode in modes:
    keys = sorted((d, s) for (m, d, s) in by if m == mode and d > 0 and (against, d, s) in by)
    if not keys:
      continue
    tables, diffs, ka, kb, n = {}, [], 0, 0, 0
    for d, s in keys:
      a, b = by[(against, d, s)], by[(mode, d, s)]
      tables[(d, s)] = [
        [a["successes"], a["trials"] - a["successes"]],
        [b["successes"], b["trials"] - b["successes"]],
      ]
      ka, kb, n = ka + a["successes"], kb + b["successes"], n + a["trials"]
      diffs += [
        x - y
        for x, y in zip(a["seam_jump_mm"], b["seam_jump_mm"], strict=True)
        if x is not None and y is not None
      ]
    test = significance.cmh_test(tables)
    mean = float(np.mean(diffs)) if diffs else float("nan")
    half = 1.96 * float(np.std(diffs, ddof=1)) / np.sqrt(len(diffs)) if len(diffs) > 1 else np.nan
    lines.append(
      f"| {mode} | {len(keys)} | {ka}/{n} vs {kb}/{n} | {test.p_value:.3g} "
      f"| {mean:+.1f} [{mean - half:+.1f}, {mean + half:+.1f}] (n={len(diffs)}) |"
    )
  return "\n".join(lines)


def plot(rows: list[dict], path: pathlib.Path) -> pathlib.Path:
  """Success rate (with 95% intervals) and seam jump against the delay, one line per mode."""
  fig, (ax1, ax2) = plots.pyplot().subplots(1, 2, figsize=(9, 3.5))
  by = cells(rows)
  for execution in dict.fromkeys(e for e, _ in by):
    keys = [k for k in by if k[0] == execution]
    d = np.array([k[1] for k in keys])
    plots.success_curve(ax1, d, [(by[k]["k"], by[k]["n"]) for k in keys], execution)
    seam = [np.nan if by[k]["seam_mm"] is None else by[k]["seam_mm"] for k in keys]
    ax2.plot(d, seam, marker="o", label=execution)
  ax1.set(xlabel="delay (control steps)", ylabel="success rate", ylim=(0, 1))
  ax2.set(xlabel="delay (control steps)", ylabel="seam jump (mm)")
  for ax in (ax1, ax2):
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
  return plots.save(fig, path)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--run", required=True)
  parser.add_argument("--task", required=True)
  parser.add_argument("--out", required=True, type=pathlib.Path, help="JSONL, one line per cell")
  parser.add_argument("--plot", type=pathlib.Path, help="write the figure here")
  parser.add_argument("--delays", default="0,2,4,6")
  parser.add_argument("--executions", default=",".join(delayed.EXECUTIONS))
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument("--trials", type=int, default=20)
  parser.add_argument("--max-steps", type=int, default=200)
  parser.add_argument("--camera", default="gripperPOV")
  parser.add_argument("--prefix-mode", default="soft", choices=["soft", "hard"])
  args = parser.parse_args(argv)
  ints = lambda s: tuple(int(x) for x in s.split(","))
  rows = run(
    args.run,
    args.task,
    args.out,
    delays=ints(args.delays),
    executions=tuple(args.executions.split(",")),
    seeds=ints(args.seeds),
    trials=args.trials,
    max_steps=args.max_steps,
    camera=args.camera,
    prefix_mode=args.prefix_mode,
  )
  print(table(rows))
  print()
  print(comparisons(rows))
  if args.plot:
    print(f"wrote {plot(rows, args.plot)}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
