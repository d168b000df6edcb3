"""Where a step's time goes: a jax.profiler trace, each XLA thunk mapped to the op it came from.

  python -m controlvla_jax.bench.profile train --memory 2      # paper denoiser, batch 64
  python -m controlvla_jax.bench.profile sample --memory 2     # one batch-1 denoising step

Thunk times come from the trace's events; each thunk's name is looked up in the compiled HLO to
find its JAX source op (`op_name` metadata). Printed: time by kind of thunk (ynn_fusion = a
YNNPACK matmul, *_fusion = XLA loop fusions, while = a rolled loop), then by source op.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile

import jax

from controlvla_jax.bench import tasks, timing
from controlvla_jax.models import config as mc


def op_names(hlo_text: str) -> dict[str, tuple[str, str]]:
  """HLO instruction name -> (result shape, JAX op_name)."""
  out = {}
  for line in hlo_text.splitlines():
    m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+)", line)
    if m:
      op = re.search(r'op_name="([^"]+)"', line)
      out[m.group(1)] = (m.group(2), op.group(1) if op else "")
  return out


def thunk_times(fn, calls: int, names: dict) -> tuple[collections.Counter, collections.Counter]:
  """ms per call by thunk kind and by (kind, source op), from a trace of `calls` calls of fn()."""
  with tempfile.TemporaryDirectory() as tmp:
    with jax.profiler.trace(tmp):
      for _ in range(calls):
        fn()
    (path,) = glob.glob(f"{tmp}/**/*.trace.json.gz", recursive=True)[-1:]
    events = json.load(gzip.open(path))["traceEvents"]
  kinds, ops = collections.Counter(), collections.Counter()
  for e in events:
    if e.get("ph") == "X" and e["name"] in names:
      ms = e.get("dur", 0) / calls / 1e3
      kind = re.sub(r"[.\d]+$", "", e["name"])
      kinds[kind] += ms
      source = re.sub(r"^jit\(\w+\)/", "", names[e["name"]][1])
      ops[(kind, source[:80])] += ms
  return kinds, ops


def train(memory: int, batch: int, calls: int = 3):
  task = tasks.denoiser_train_task(mc.paper(), batch, memory)
  names = op_names(task.step_fn.lower(task.state, task.batch).compile().as_text())
  _, state = timing.time_train_steps(task.step_fn, task.state, task.batch, 1)
  return thunk_times(timing.TrainSteps(task.step_fn, state, task.batch), calls, names)


def sample(memory: int, calls: int = 20):
  _, step, (state, _, noise, cache, time_kv) = tasks.denoiser_sampler(mc.paper(), memory)
  names = op_names(step.lower(state, cache, time_kv, noise).compile().as_text())
  fn = lambda: timing.block(step(state, cache, time_kv, noise))
  for _ in range(5):
    fn()
  return thunk_times(fn, calls, names)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("what", choices=["train", "sample"])
  parser.add_argument("--memory", type=int, default=2, help="memory tokens without time")
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--top", type=int, default=25)
  args = parser.parse_args(argv)
  kinds, ops = train(args.memory, args.batch) if args.what == "train" else sample(args.memory)
  print(
    f"paper denoiser {args.what}, memory {args.memory + 1} tokens: {sum(kinds.values()):.1f} ms "
    f"of thunks per call (load {timing.load_average():.1f})"
  )
  for kind, ms in kinds.most_common(12):
    print(f"{ms:9.2f} ms  {kind}")
  print("by source op:")
  for (kind, source), ms in ops.most_common(args.top):
    print(f"{ms:9.2f} ms  {kind:26s} {source}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
