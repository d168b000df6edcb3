"""One real study cell end to end, an old checkout of the code against a new one, on this machine.

  python benchmarks/study_cell.py --old OLD_ROOT --new NEW_ROOT --data DATA_DIR \
      [--steps 2000] [--seeds 0 1 2] [--trials 30] [--out DIR] [--json F]

The cell is configs/sim_study.py's main cell (bin-picking-v3, 10 demos, `controlvla`: the kept
diffusion prior of docs/results/sim_study/priors fine-tuned at the study's batch and learning
rate, then its in-domain test trials), run by each checkout's own `studies.runner.run_cell` in a
fresh process with its own empty out_dir and JAX compilation cache (the first cell of a study:
nothing compiled yet), on the few-shot set collected in DATA_DIR (`<DATA_DIR>/fewshot_bin_picking*`,
as `controlvla study` collects it). Two cell sizes: the first seed alone, and every seed of
`--seeds` (the old runner trains them one after another, the new one as a batch). The arms run
one after another, old then new for each size, and each records the load average; `--steps`
below the study's 2,000 shortens both arms alike (the trials then test a less trained policy).

Printed: a table of each arm's wall time by part (process start and imports; the training's
compiles and steps; the evaluations; what is left: checkpoints, the prior's restore, data
loading) and its CPU time, and per seed the successes of both arms and how many of the trials
agree (success and length). --json writes the arms' records and the table's figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import pathlib
import re
import resource
import shutil
import subprocess
import sys
import time

CELL = ("bin-picking-v3", 10, "controlvla")
_COMPILE = re.compile(r"Finished XLA compilation of (.+?) in ([0-9.e-]+) sec")
_CACHE_HIT = re.compile(r"persistent compilation cache hit for '?([^' ]+)", re.IGNORECASE)


class _Compiles(logging.Handler):
  """JAX's compile log lines (jax_log_compiles) gathered as (name, seconds, wall clock at end)."""

  def __init__(self):
    super().__init__(logging.DEBUG)
    self.compiles, self.hits = [], []

  def emit(self, record):
    text = record.getMessage()
    if m := _COMPILE.search(text):
      self.compiles.append((m.group(1), float(m.group(2)), time.time()))
    elif m := _CACHE_HIT.search(text):
      self.hits.append(m.group(1))


def _cpu_s() -> float:
  own = resource.getrusage(resource.RUSAGE_SELF)
  kids = resource.getrusage(resource.RUSAGE_CHILDREN)
  return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def child(args) -> None:
  """One arm, in this process: the cell's seeds through this checkout's runner."""
  started = time.time()
  import jax

  jax.config.update("jax_log_compiles", True)
  handler = _Compiles()
  logging.getLogger("jax").addHandler(handler)  # its children's records reach it once each
  for name in ("jax", "jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler"):
    logging.getLogger(name).setLevel(logging.DEBUG)
  from controlvla_jax import config as config_lib
  from controlvla_jax.data import rlds
  from controlvla_jax.studies import runner, runs
  from controlvla_jax.studies.trials import read_trials

  rlds.import_tf()
  out = pathlib.Path(args.out)
  base = config_lib.load("sim_study")
  study = dataclasses.replace(
    base,
    out_dir=str(out / "study"),
    results_dir=str(out / "results"),
    results_md="",
    finetune_steps=args.steps,
    seeds=tuple(args.seeds),
    trials=args.trials,
    perturbations=(),  # the cell's 30 in-domain test trials
    scaling_task="",
    matched_curve_steps=(),
    matched_curve_seeds=(),
  )
  (out / "study").mkdir(parents=True, exist_ok=True)
  (out / "study" / "data").symlink_to(pathlib.Path(args.data).resolve())
  kept = pathlib.Path(args.root) / base.results_dir / "priors" / "diffusion"
  shutil.copytree(kept, out / "results" / "priors" / "diffusion")
  imported = time.time()
  done: set = set()
  cells = []
  for seed in study.seeds:
    cell = (*CELL, seed)
    t = time.time()
    runner.run_cell(study, done, cell)
    cells.append({"cell": list(cell), "start": t, "end": time.time()})
  rows = read_trials(study)
  for c in cells:
    run = runs.finetune_config(study, *c["cell"])[1]
    c["train_s"] = runs.train_seconds(run)
    mine = [r for r in rows if r["seed"] == c["cell"][3]]
    c["trials"] = [[r["layout_seed"], bool(r["success"]), r["steps"]] for r in mine]
    c["eval_s"] = sum(r["eval_s_per_trial"] for r in mine)
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    rates = sorted(m["steps_per_s"] for m in metrics[1:] if "steps_per_s" in m)
    c["median_steps_per_s"] = rates[len(rates) // 2] if rates else None
  record = {
    "root": args.root,
    "seeds": list(study.seeds),
    "steps": args.steps,
    "imports_s": imported - started,
    "cells": cells,
    "compiles": handler.compiles,
    "cache_hits": handler.hits,
    "cpu_s": _cpu_s(),
    "end": time.time(),
    "load_end": os.getloadavg()[0],
  }
  (out / "arm.json").write_text(json.dumps(record, indent=1))


def _kind(name: str) -> str:
  if "guarded_step" in name or "train_step" in name or "vmap" in name:
    return "train"
  if "_sample" in name:
    return "sampler"
  return "other"


def summarize(arm: dict) -> dict:
  """An arm's wall time by part, from its record and the parent's timings."""
  cells = arm["cells"]
  train = sum(c["train_s"] or 0.0 for c in cells)
  evals = sum(c["eval_s"] for c in cells)
  compiles = {"train": 0.0, "sampler": 0.0, "other": 0.0}
  for name, s, _ in arm["compiles"]:
    compiles[_kind(name)] += s
  # An ensemble records each member's share of one run: the run's wall time is their sum.
  total = arm["wall_s"]
  start = arm["imports_s"] + (arm["spawned_to_start_s"] or 0.0)
  return {
    "wall_s": total,
    "cpu_s": arm["cpu_s"],
    "start_and_imports_s": start,
    "train_s": train,
    "train_compile_s": compiles["train"],
    "train_steps_s": train - compiles["train"],
    "eval_s": evals,
    "sampler_compile_s": compiles["sampler"],
    "other_compile_s": compiles["other"],
    "rest_s": total - start - train - evals,
    "median_steps_per_s": [c["median_steps_per_s"] for c in cells],
    "load_start": arm["load_start"],
    "load_end": arm["load_end"],
  }


def agreement(old: dict, new: dict) -> list[dict]:
  out = []
  for a, b in zip(old["cells"], new["cells"], strict=True):
    ta = {t[0]: t[1:] for t in a["trials"]}
    tb = {t[0]: t[1:] for t in b["trials"]}
    out.append(
      {
        "seed": a["cell"][3],
        "old_successes": sum(t[0] for t in ta.values()),
        "new_successes": sum(t[0] for t in tb.values()),
        "trials": len(ta),
        "same_success": sum(ta[k][0] == tb.get(k, [None])[0] for k in ta),
        "same_trial": sum(ta[k] == tb.get(k) for k in ta),
      }
    )
  return out


def run_arm(root: str, seeds: list[int], args, out: pathlib.Path) -> dict:
  if out.exists():
    shutil.rmtree(out)
  out.mkdir(parents=True)
  env = dict(os.environ)
  client = pathlib.Path(root) / "packages" / "controlvla-client" / "src"
  env["PYTHONPATH"] = f"{root}:{client}"
  env["JAX_COMPILATION_CACHE_DIR"] = str(out / "jax_cache")  # nothing compiled yet
  env.setdefault("JAX_PLATFORMS", "cpu")
  cmd = [sys.executable, __file__, "--child", "--root", root, "--out", str(out)]
  cmd += ["--data", args.data, "--steps", str(args.steps), "--trials", str(args.trials)]
  cmd += ["--seeds", *map(str, seeds)]
  git = ["git", "-C", root]
  commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True).stdout
  dirty = subprocess.run([*git, "status", "--porcelain"], capture_output=True, text=True).stdout
  load, t0, cpu0 = os.getloadavg()[0], time.time(), _cpu_s()
  with open(out / "log.txt", "w") as log:
    subprocess.run(cmd, env=env, cwd=root, stdout=log, stderr=subprocess.STDOUT, check=True)
  arm = json.loads((out / "arm.json").read_text())
  arm["wall_s"] = time.time() - t0
  arm["load_start"] = load
  arm["spawned_to_start_s"] = None
  arm["commit"], arm["dirty_files"] = commit.strip(), len(dirty.splitlines())
  # The child's own CPU time misses its interpreter start; the parent's children total has it.
  arm["cpu_s"] = max(arm["cpu_s"], _cpu_s() - cpu0)
  return arm


def table(results: list[dict]) -> str:
  head = (
    "| arm | seeds | wall s | CPU s | start+imports | train compile | train steps | evaluation"
    " | rest | steps/s | load |"
  )
  lines = [head, "|" + " --- |" * 11]
  for r in results:
    s = r["summary"]
    rates = ", ".join(f"{x:.2f}" for x in s["median_steps_per_s"] if x)
    lines.append(
      f"| {r['arm']} | {len(r['record']['seeds'])} | {s['wall_s']:.0f} | {s['cpu_s']:.0f} "
      f"| {s['start_and_imports_s']:.0f} | {s['train_compile_s']:.0f} | {s['train_steps_s']:.0f} "
      f"| {s['eval_s']:.0f} (sampler compile {s['sampler_compile_s']:.0f}) | {s['rest_s']:.0f} "
      f"| {rates} | {s['load_start']:.1f}-{s['load_end']:.1f} |"
    )
  return "\n".join(lines)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--old", help="the old checkout's root")
  p.add_argument("--new", default=str(pathlib.Path(__file__).resolve().parents[1]))
  p.add_argument("--data", required=True, help="a folder with the study's fewshot_bin_picking set")
  p.add_argument("--steps", type=int, default=2000)
  p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
  p.add_argument("--trials", type=int, default=30)
  p.add_argument("--sizes", type=int, nargs="+", default=[1, 3], help="seeds per cell run")
  p.add_argument("--out", default="/tmp/study_cell")
  p.add_argument("--json", default=None)
  p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--root", default=None, help=argparse.SUPPRESS)
  args = p.parse_args()
  if args.child:
    return child(args)
  results = []
  for size in args.sizes:
    pair = []
    for arm, root in (("old", args.old), ("new", args.new)):
      if not root:
        continue
      seeds = args.seeds[:size]
      print(f"{arm} ({root}), seeds {seeds} ...", flush=True)
      rec = run_arm(
        str(pathlib.Path(root).resolve()), seeds, args, pathlib.Path(args.out) / f"{arm}_{size}"
      )
      res = {"arm": arm, "record": rec, "summary": summarize(rec)}
      print(table([res]).splitlines()[-1], flush=True)
      results.append(res)
      pair.append(res)
    if len(pair) == 2:
      pair[1]["agreement"] = agreement(pair[0]["record"], pair[1]["record"])
      pair[1]["speedup"] = pair[0]["summary"]["wall_s"] / pair[1]["summary"]["wall_s"]
      print(f"speedup {pair[1]['speedup']:.2f}x; trials: {pair[1]['agreement']}", flush=True)
    if args.json:  # after every pair: a long run that is stopped keeps what it measured
      pathlib.Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
  print(table(results))
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
  main()
