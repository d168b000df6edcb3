"""Study results: one JSON line per evaluated cell, then RESULTS.md with a table and plots."""

from __future__ import annotations

import collections
import dataclasses
import json
import pathlib

from controlvla_jax.sim.evaluate import EvalResult, wilson_interval

LABELS = {
  "controlvla": "ControlVLA (`full` mode)",
  "no_object_branch": "w/o object-centric (`full`)",
  "no_zero_init": "w/o zero init (`full`)",
  "branch_no_pretrain": "w/o pre-training (`full`)",
  "dp_scratch": "Diffusion Policy, scratch",
  "branch_only": "ControlVLA, gradient-masked `branch` preset (branch only trains)",
  "dp_scratch_matched": "Diffusion Policy, scratch, pre-training's steps + B (compute-matched)",
  "controlvla_flow": "ControlVLA, flow-matching head (`full`; the paper's ControlVLA@pi0)",
  "flow_no_object_branch": "flow-matching head w/o object-centric (`full`)",
}


def read(path: pathlib.Path) -> list[dict]:
  if not path.exists():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append(path: pathlib.Path, cell: tuple, result: EvalResult) -> None:
  row = {
    "cell": list(cell),
    "task": result.task,
    "camera": result.camera,
    "successes": result.successes,
    "trials": len(result.trials),
    "per_trial": [dataclasses.asdict(t) for t in result.trials],
  }
  with path.open("a") as f:
    f.write(json.dumps(row) + "\n")


def pooled(rows: list[dict]) -> dict[tuple, tuple[int, int]]:
  """(task, demos, variant) -> (successes, trials) summed over training seeds."""
  acc: dict[tuple, list[int]] = collections.defaultdict(lambda: [0, 0])
  for r in rows:
    task, demos, variant, _ = r["cell"]
    acc[(task, demos, variant)][0] += r["successes"]
    acc[(task, demos, variant)][1] += r["trials"]
  return {k: (v[0], v[1]) for k, v in acc.items()}


def table(study, rows: list[dict]) -> str:
  stats = pooled(rows)
  cols = [(t, d) for t in study.eval_tasks for d in study.demos]
  head = "| variant | " + " | ".join(f"{t} ({d} demos)" for t, d in cols) + " | mean |"
  lines = [head, "|" + " --- |" * (len(cols) + 2)]
  for v in study.variants:
    cells, rates = [], []
    for t, d in cols:
      if (t, d, v) not in stats:
        cells.append("-")
        continue
      k, n = stats[(t, d, v)]
      lo, hi = wilson_interval(k, n)
      rates.append(k / n)
      cells.append(f"{k / n:.0%} [{lo:.0%}, {hi:.0%}] ({k}/{n})")
    mean = f"{sum(rates) / len(rates):.0%}" if rates else "-"
    lines.append(f"| {LABELS.get(v, v)} | " + " | ".join(cells) + f" | {mean} |")
  return "\n".join(lines)


def write(study, results: pathlib.Path, out: pathlib.Path, wall_s: float) -> pathlib.Path:
  from controlvla_jax.sim import plots

  rows = read(results)
  bars = plots.bars(study, pooled(rows), out / "results.png")
  curve = plots.scaling(study, pooled(rows), out / "scaling.png") if study.scaling_task else None
  md = [
    f"# Meta-World few-shot study ({study.camera} camera, {study.image_size} px)",
    "",
    f"Pre-training: {len(study.pretrain_tasks)} tasks x {study.pretrain_episodes} demos, "
    f"{study.pretrain_steps} steps ({study.pretrain_config}). Fine-tuning: "
    f"{study.finetune_steps} steps for every arm (B), "
    f"batch {study.batch_size}, seeds {list(study.seeds)}. Evaluation: {study.trials} "
    f"trials per seed on held-out layouts, at most {study.eval_max_steps} steps, through the "
    f"policy server and the chunk broker (actions 0..7 of each chunk: the simulation waits "
    f"for the policy). Success rates are "
    f"pooled over seeds with 95% Wilson intervals. Wall time {wall_s / 60:.1f} min.",
    "",
    table(study, rows),
    "",
    f"![success rates]({bars.name})",
  ]
  if curve:
    md += ["", f"Data scaling on {study.scaling_task}:", "", f"![data scaling]({curve.name})"]
  path = out / "RESULTS.md"
  path.write_text("\n".join(md) + "\n")
  print("\n".join(md[4:-2]))
  return path
