"""Are trained weights the same on another CPU? Trains one study cell a few steps under variants
of the host, each in a fresh process, and compares the final weights with the first run's.

A training run on one machine is bitwise repeatable (the study's reruns show it). A study that
moves between machines is not: XLA's CPU compiler emits code for the instruction set it finds
(AVX-512 here, AVX2 or less elsewhere), and its threaded kernels split the work by the number
of cores, so the same program rounds differently on another host. The variants:

  default           this host as it is, twice (is training repeatable?)
  max_isa=AVX2      XLA_FLAGS=--xla_cpu_max_isa=AVX2: the code an AVX2-only CPU gets
  one core          pinned to one core (os.sched_setaffinity) before JAX starts

Prints a table (steps, fingerprint, parameters that differ from the first run, the largest
difference, the last logged loss) and writes it as JSON with --out.

  python -m controlvla_jax.studies.probes.determinism --steps 60 \
      --out docs/results/cpu_determinism.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

VARIANTS = {
  "default": {},
  "default (again)": {},
  "max_isa=AVX2": {"XLA_FLAGS": "--xla_cpu_max_isa=AVX2"},
  "one core": {"CONTROLVLA_PIN_CORE": "0"},
}


def train(run: str, steps: int, config: str, task: str) -> None:
  """One short training of the cell `task`/10 demos/dp_scratch/seed 0, in this process."""
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  import dataclasses

  if "CONTROLVLA_PIN_CORE" in os.environ:
    os.sched_setaffinity(0, {int(os.environ["CONTROLVLA_PIN_CORE"])})
  # JAX loads here, after the pin: every import of JAX in this module sits inside the function
  # that a fresh process runs with its own XLA_FLAGS and affinity.
  from controlvla_jax import config as config_lib
  from controlvla_jax.data import rlds
  from controlvla_jax.studies import runs

  rlds.import_tf()
  study = config_lib.load(config)
  cfg, run = runs.finetune_config(
    study, task, 10, "dp_scratch", 0, steps=steps, run=pathlib.Path(run)
  )
  cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, log_every=10))
  runs.train_cell(cfg, "dp_scratch", None)


def params(run: pathlib.Path) -> dict:
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  import jax
  import numpy as np
  from flax import nnx

  from controlvla_jax.studies import priors
  from controlvla_jax.training import checkpoints

  _, module, _, _ = checkpoints.load_policy(run, priors.final_step(run))
  leaves = jax.tree_util.tree_leaves_with_path(nnx.state(module, nnx.Param))
  return {jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--config", default="sim_study", help="the study whose data and cell to train")
  p.add_argument("--task", default="bin-picking-v3")
  p.add_argument("--steps", type=int, default=60)
  p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
  p.add_argument("--out", help="write the table as JSON here")
  p.add_argument("--_train", nargs=1, help=argparse.SUPPRESS)  # the child process
  args = p.parse_args(argv)
  if args._train:
    train(args._train[0], args.steps, args.config, args.task)
    return 0

  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  import numpy as np

  from controlvla_jax.studies import priors

  rows, first = [], None
  with tempfile.TemporaryDirectory() as tmp:
    for name in args.variants:
      run = pathlib.Path(tmp) / name.replace(" ", "_").replace("=", "_").replace("(", "")
      env = {**os.environ, **VARIANTS[name]}
      if "XLA_FLAGS" not in VARIANTS[name]:
        env.pop("XLA_FLAGS", None)
      cmd = [sys.executable, __file__, "--config", args.config, "--task", args.task]
      cmd += ["--steps", str(args.steps), "--_train", str(run)]
      print(f"{name}: training {args.steps} steps ...", flush=True)
      subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
      weights = params(run)
      metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
      loss = [m["loss"] for m in metrics if "loss" in m][-1]
      if first is None:
        first = weights
      differ = sum(int((weights[k] != first[k]).sum()) for k in first)
      largest = max(float(np.abs(weights[k].astype(np.float64) - first[k]).max()) for k in first)
      rows.append(
        {
          "variant": name,
          "steps": args.steps,
          "fingerprint": priors.fingerprint(run),
          "params_differ": differ,
          "params": sum(w.size for w in first.values()),
          "max_abs_diff": largest,
          "last_loss": loss,
        }
      )
  from controlvla_jax import provenance

  host = provenance.machine()
  print(
    f"\nhost: {host['cpu']}, {host['cores']} cores, {host.get('lscpu_flags')}, jax {host['jax']}"
  )
  print(f"load {os.getloadavg()[0]:.1f}")
  print(
    "| variant | steps | fingerprint | parameters differing from the first | max abs diff | loss |"
  )
  print("| --- | --- | --- | --- | --- | --- |")
  for r in rows:
    print(
      f"| {r['variant']} | {r['steps']} | `{r['fingerprint']}` | {r['params_differ']:,} of "
      f"{r['params']:,} | {r['max_abs_diff']:.3g} | {r['last_loss']:.6f} |"
    )
  if args.out:
    info = {
      "machine": host,
      "versions": provenance.versions(),
      "load": round(os.getloadavg()[0], 2),
    }
    pathlib.Path(args.out).write_text(json.dumps({**info, "rows": rows}, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
