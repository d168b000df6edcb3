"""Rerunning one cell of a study: train it again from nothing but the study's command (its data
collected again where it is missing, its prior kept or pre-trained again), evaluate it on the same
test layouts with the same sampler noise, and compare every trial with the committed one.

A cell whose trials all come back equal (success and episode length) shows that the committed
numbers follow from the code and the config alone on this machine: the data, the training and
the rollouts are deterministic. A difference names the trials that differ; the committed trials
stay as they are. Another host trains other weights from the same command (XLA compiles for its
CPU: studies/probes/determinism.py), so across machines the rerun measures how far that goes; the
comparison names the prior and the data of both sides. Only trials with a `noise_seed` can match
exactly (older ones drew their noise in the server): for them the rerun compares the success
counts only.

  controlvla study --config sim_study --rerun hand-insert-v3/10/controlvla/1
  controlvla study --config sim_study --rerun 'bin-picking-v3/10/*/*'     # a whole table
writes <out_dir>/rerun/<cell>/ (the run) and <out_dir>/rerun/<cell>.json (the comparison, with
the rerun's trials), and adds the comparison to <results_dir>/reruns.jsonl, which the report
shows.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import socket

from controlvla_jax.data import rlds
from controlvla_jax.errors import UserError
from controlvla_jax.sim import evaluate
from controlvla_jax.studies import datasets, grid, priors, runner, runs
from controlvla_jax.studies.cells import cell_run, cells, select
from controlvla_jax.studies.study_config import budget
from controlvla_jax.studies.trials import cell_key, read_trials, reruns_path, trial_rows
from controlvla_jax.studies.variants import VARIANTS


def parse_cell(study, text: str) -> tuple:
  """TASK/DEMOS/VARIANT/SEED, one of the study's cells."""
  parts = text.split("/")
  try:
    cell = (parts[0], int(parts[1]), parts[2], int(parts[3]))
    if len(parts) != 4:
      raise ValueError
  except (IndexError, ValueError):
    raise UserError(
      f"--rerun {text!r}", "give TASK/DEMOS/VARIANT/SEED, e.g. hand-insert-v3/10/controlvla/1"
    ) from None
  known = list(cells(study))
  if cell not in known:
    raise UserError(
      f"--rerun {text!r} is not a cell of study {study.name}",
      "`controlvla study --config NAME --status` lists them",
    )
  return cell


def select_done(study, patterns: tuple[str, ...]) -> list[tuple]:
  """The done cells (in-domain trials committed) that match the glob patterns over
  task/demos/variant/seed (`cells.select`), in cell order: `--rerun 'bin-picking-v3/10/*/*'`
  reruns a whole table. A pattern without a glob character must name a cell (`parse_cell`)."""
  for p in patterns:
    if not any(ch in p for ch in "*?["):
      parse_cell(study, p)
  done = {cell_key(r) for r in read_trials(study)}
  chosen = [
    c
    for c in select(study, tuple(patterns), flag="--rerun")
    if ("main", *c[:4], None, budget(study, c[2])) in done
  ]
  if not chosen:
    raise UserError(
      f"--rerun {' '.join(patterns)}: no done cell matches",
      "`controlvla study --config NAME --status` says which cells are done",
    )
  return chosen


def compare(committed: list[dict], replayed: list[dict]) -> dict:
  """Trial by trial (matched on the layout seed): how many replayed trials equal the committed
  ones in success and length, which differ, and the success counts of both."""
  old = {r["layout_seed"]: r for r in committed}
  same, differ = 0, []
  exact = all(r.get("noise_seed") is not None for r in committed) and bool(committed)
  for r in replayed:
    o = old.get(r["layout_seed"])
    if o is None:
      raise ValueError(f"layout {r['layout_seed']} has no committed trial")
    if (o["success"], o["steps"]) == (r["success"], r["steps"]):
      same += 1
    else:
      differ.append(
        {
          "trial": r["trial"],
          "layout_seed": r["layout_seed"],
          "committed": [o["success"], o["steps"]],
          "replayed": [r["success"], r["steps"]],
        }
      )
  return {
    "trials": len(replayed),
    "exact": exact,
    "same": same,
    "differ": differ,
    "committed_successes": sum(bool(o["success"]) for o in committed),
    "replayed_successes": sum(bool(r["success"]) for r in replayed),
  }


def rerun(study, cell: tuple, retrain: bool = False) -> dict:
  """Trains and evaluates `cell` again (in-domain) beside the study's runs; returns (and writes)
  the comparison with its committed trials. An earlier rerun's run directory is resumed (a
  finished one is only evaluated again) unless `retrain`, which deletes it first."""
  task, demos, variant, seed = cell
  key = ("main", task, demos, variant, seed, None, budget(study, variant))
  committed = [r for r in read_trials(study) if cell_key(r) == key]
  if not committed:
    raise UserError(
      f"cell {'/'.join(map(str, cell))} has no committed trials to compare with",
      "run the study first (or pick a done cell: --status)",
    )
  rlds.import_tf()
  datasets.collect_data(study)
  datasets.check_data(study)  # warns where this machine's data is not the committed data
  out = pathlib.Path(study.out_dir) / "rerun"
  name = cell_run(study, *cell).name
  if retrain and (out / name).exists():
    shutil.rmtree(out / name)
  v = VARIANTS[variant]
  pre = runs.pretrain(study, v.head) if v.pretrained else None
  cfg, run = runs.finetune_config(study, task, demos, variant, seed, run=out / name)
  runs.train_cell(cfg, variant, pre)
  res = runner.evaluate_run(
    study, key, run, len(committed), evaluate.EVAL_SEED_OFFSET, progress=True
  )
  rows = trial_rows(study, key, res, evaluate.EVAL_SEED_OFFSET, {})
  result = {
    "cell": list(cell),
    "prior": {
      "committed": sorted({str(r.get("prior")) for r in committed}),
      "replayed": priors.fingerprint(pre) if pre else None,
    },
    "data": {
      "committed": sorted({str(r.get("data")) for r in committed}),
      "replayed": datasets.task_data(study, task),
    },
    **compare(committed, rows),
    "rows": rows,
  }
  (out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
  record = {k: v for k, v in result.items() if k != "rows"}
  record |= {"load": round(os.getloadavg()[0], 2), "host": socket.gethostname()}
  grid.append(reruns_path(study), [record])  # the report's table of reruns
  return result


def describe(result: dict) -> str:
  cell = "/".join(map(str, result["cell"]))
  lines = [
    f"rerun of {cell}: {result['replayed_successes']}/{result['trials']} successes "
    f"(committed {result['committed_successes']}/{result['trials']})",
  ]
  if result["exact"]:
    lines.append(
      f"{result['same']} of {result['trials']} trials equal the committed ones "
      "(success and length, the same layout and sampler noise)"
    )
    for d in result["differ"]:
      lines.append(
        f"  trial {d['trial']} (layout {d['layout_seed']}): committed {d['committed']}, "
        f"replayed {d['replayed']}"
      )
  else:
    lines.append(
      "the committed trials drew their sampler noise in the server: only the counts compare"
    )
  for what in ("prior", "data"):
    if what in result:
      lines.append(
        f"{what}: committed {result[what]['committed']}, replayed {result[what]['replayed']}"
      )
  return "\n".join(lines)
