"""Our paper denoiser against the real Diffusion Policy transformer, side by side in one run.

  .venv/bin/python benchmarks/cpu_peer.py --peer-python TORCH_VENV/bin/python \
      --peer-root DIFFUSION_POLICY_CHECKOUT --rounds 3 --json benchmarks/cpu_peer.json

Each round times, back to back: our training step (the project's train_step: AdamW, EMA; the
paper denoiser on random memory tokens, batch 64) then the peer's (benchmarks/peer_torch.py in a
subprocess that stays up), then our batch-1 denoising step (inside a DDIM-16 chunk: chunk / 16,
memory K/V cached) then the peer's batch-1 forward (as its sampler calls it every step). The ratio
of each pair is reported, and the spread of the pairs: the machine is shared, so only pairs
measured moments apart compare. Prints a table, writes JSON with the machine and the load.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys

import jax


def ours(dtype: str, memory: int, batch: int):
  from controlvla_jax.bench import tasks, timing
  from controlvla_jax.models import config as mc

  cfg = mc.paper(compute_dtype=dtype)
  task = tasks.denoiser_train_task(cfg, batch, memory - 1)
  task.step_fn = task.step_fn.lower(task.state, task.batch).compile()
  _, task.state = timing.time_train_steps(task.step_fn, task.state, task.batch, 1)
  chunk, _, (state, mem, noise, _, _) = tasks.denoiser_sampler(cfg, memory - 1)
  chunk = chunk.lower(state, mem, noise).compile()
  steps = cfg.diffusion.inference_steps

  def train(repeats):
    t, task.state = timing.time_train_steps(task.step_fn, task.state, task.batch, repeats, warmup=0)
    return t

  def step(repeats):
    t = timing.median_ms(lambda: timing.block(chunk(state, mem, noise)), max(2, repeats // 4))
    return {
      k: (v / steps if k in ("ms", "cpu_ms", "min_ms", "max_ms") else v) for k, v in t.items()
    }

  return train, step


class Peer:
  def __init__(self, python: str, root: str, memory: int):
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}  # see controlvla_jax/bench/reference.py
    script = pathlib.Path(__file__).with_name("peer_torch.py")
    self.proc = subprocess.Popen(
      [python, str(script), "--root", root, "--memory", str(memory)],
      stdin=subprocess.PIPE,
      stdout=subprocess.PIPE,
      text=True,
      env=env,
    )
    self.info = json.loads(self.proc.stdout.readline())

  def __call__(self, **req) -> dict:
    self.proc.stdin.write(json.dumps(req) + "\n")
    self.proc.stdin.flush()
    return json.loads(self.proc.stdout.readline())

  def close(self):
    self.proc.stdin.write(json.dumps({"what": "quit"}) + "\n")
    self.proc.stdin.close()
    self.proc.wait(timeout=60)


def run(args) -> dict:
  from controlvla_jax import provenance
  from controlvla_jax.bench import timing

  out = {"machine": provenance.machine(), "load_start": timing.load_average(), "rounds": []}
  for memory in args.memory:
    peer = Peer(args.peer_python, args.peer_root, memory)
    out["peer"] = peer.info
    for dtype in args.dtypes:
      train, step = ours(dtype, memory, args.batch)
      for r in range(args.rounds):
        row = {"memory_tokens": memory, "dtype": dtype, "round": r, "load": timing.load_average()}
        if memory <= args.train_max_memory:
          row["ours_train"] = train(args.train_repeats)
          row["peer_train"] = peer(
            what="train", repeats=args.train_repeats, batch=args.batch, dtype=dtype
          )
        row["ours_step"] = step(args.step_repeats)
        row["peer_step"] = peer(what="step", repeats=args.step_repeats, dtype=dtype)
        out["rounds"].append(row)
        print(line(row), file=sys.stderr, flush=True)
    peer.close()
  out["load_end"] = timing.load_average()
  return out


def line(row) -> str:
  s = f"{row['memory_tokens']}-token memory, {row['dtype']}, round {row['round']} (load {row['load']:.1f}): "
  if "ours_train" in row:
    s += (
      f"train {row['ours_train']['ms']:.0f} vs {row['peer_train']['ms']:.0f} ms "
      f"(speed {row['peer_train']['ms'] / row['ours_train']['ms']:.2f}x); "
    )
  return s + (
    f"batch-1 step {row['ours_step']['ms']:.1f} vs {row['peer_step']['ms']:.1f} ms "
    f"({row['ours_step']['ms'] / row['peer_step']['ms']:.2f}x the peer's time)"
  )


def summary(out) -> str:
  lines = [
    "| memory | compute | figure | ours (median) | peer (median) | pair ratios | median ratio |",
    "|---|---|---|---|---|---|---|",
  ]
  groups = {}
  for row in out["rounds"]:
    groups.setdefault((row["memory_tokens"], row["dtype"]), []).append(row)
  for (memory, dtype), rows in groups.items():
    for kind, label, ratio in (
      ("train", "train step, batch 64: our speed / peer's", lambda o, p: p / o),
      ("step", "batch-1 step: our time / peer's", lambda o, p: o / p),
    ):
      pairs = [
        (r[f"ours_{kind}"]["ms"], r[f"peer_{kind}"]["ms"]) for r in rows if f"ours_{kind}" in r
      ]
      if not pairs:
        continue
      ratios = [ratio(o, p) for o, p in pairs]
      lines.append(
        f"| {memory} | {dtype} | {label} | {statistics.median(o for o, _ in pairs):.1f} ms | "
        f"{statistics.median(p for _, p in pairs):.1f} ms | "
        f"{', '.join(f'{x:.2f}' for x in ratios)} | {statistics.median(ratios):.2f}x |"
      )
  return "\n".join(lines)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--peer-python", required=True)
  parser.add_argument("--peer-root", required=True)
  parser.add_argument("--memory", type=int, nargs="+", default=[3, 396])
  parser.add_argument("--dtypes", nargs="+", default=["float32"])
  parser.add_argument("--rounds", type=int, default=3)
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--train-repeats", type=int, default=3)
  parser.add_argument("--step-repeats", type=int, default=20)
  parser.add_argument(
    "--train-max-memory",
    type=int,
    default=3,
    help="train pairs only up to this memory (a 396-token step takes ~10 s)",
  )
  parser.add_argument("--json", default="benchmarks/cpu_peer.json")
  args = parser.parse_args()
  jax.config.update("jax_platforms", "cpu")
  out = run(args)
  text = summary(out)
  out["table"] = text
  pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
  print(text)
  return 0


if __name__ == "__main__":
  sys.exit(main())
