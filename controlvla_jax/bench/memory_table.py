"""Memory of a training step, without running it: XLA's buffer assignment of the compiled step.

The train step of the paper policy with its object branch is lowered on abstract inputs (nothing
is allocated) and compiled for the local backend; `compiled.memory_analysis()` gives the bytes
of its arguments (state and batch), outputs, donated aliases and temporaries (activations kept
for the backward pass, gradients, workspace). Peak = arguments + outputs - aliases + temporaries:
what the device must hold at once. On CPU this is XLA:CPU's assignment, which fuses less than
the GPU compiler and keeps bf16 operands next to f32 converts, so it is an upper bound there;
benchmarks/device.sh repeats the table on the accelerator.

  python -m controlvla_jax.bench.memory_table --json benchmarks/memory_table.json
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import pathlib
import sys
import time

import jax

from controlvla_jax import config as config_lib
from controlvla_jax.models import config as mc
from controlvla_jax.training import sharding, state as state_lib, step as step_lib

MODES = ("full", "branch_denoiser", "branch")
CARDS_GB = (16, 24, 40, 80)


@dataclasses.dataclass(frozen=True)
class Variant:
  mode: str
  dtype: str
  remat: str = "none"
  accum: int = 1

  @property
  def name(self) -> str:
    return f"{self.mode}, {self.dtype}, remat {self.remat}, accum {self.accum}"


def experiment(v: Variant, batch: int, model: mc.PolicyConfig | None = None):
  model = (model or mc.paper()).replace(compute_dtype=v.dtype, remat=v.remat).with_object_branch()
  return config_lib.ExperimentConfig(
      model=model, finetune=config_lib.FinetuneConfig(mode=v.mode),
      data=config_lib.DataConfig(batch_size=batch),
      train=config_lib.TrainConfig(steps=1000, grad_accum=v.accum))


def compiled_step(cfg):
  """The jitted train step compiled on abstract state and batch (no parameter is allocated)."""
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = jax.eval_shape(lambda: state_lib.init_state(setup, state_lib.init_params(cfg, setup)))
  batch = cfg.model.fake_batch(cfg.data.batch_size)
  batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), batch)
  return step_lib.jit_train_step(cfg, setup).lower(state, batch).compile(), state


def measure(v: Variant, batch: int, model: mc.PolicyConfig | None = None) -> dict:
  start = time.perf_counter()
  compiled, state = compiled_step(experiment(v, batch, model))
  m = compiled.memory_analysis()
  nbytes = lambda tree: sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))
  peak = m.argument_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes + m.temp_size_in_bytes
  return {**dataclasses.asdict(v), "batch": batch, "backend": jax.default_backend(),
          "argument_bytes": m.argument_size_in_bytes, "output_bytes": m.output_size_in_bytes,
          "alias_bytes": m.alias_size_in_bytes, "temp_bytes": m.temp_size_in_bytes,
          "peak_bytes": peak, "state_bytes": nbytes(state),
          "trainable_bytes": nbytes(state.trainable), "optimizer_bytes": nbytes(state.opt_state),
          "compile_s": time.perf_counter() - start}


def variants(dtypes=("float32", "bfloat16"), remats=("none", "full"), accums=(1, 4)) -> list[Variant]:
  return [Variant(m, d, r, a) for m, d, r, a in itertools.product(MODES, dtypes, remats, accums)]


def fits(peak_bytes: float) -> str:
  """The smallest of the CARDS_GB cards whose memory holds the step (a 10% margin for the
  runtime and fragmentation), or "> 80 GB"."""
  for gb in CARDS_GB:
    if peak_bytes * 1.1 <= gb * 1e9:
      return f"{gb} GB"
  return f"> {CARDS_GB[-1]} GB"


def table(rows: list[dict]) -> str:
  lines = ["| mode | compute | remat | accum | state | temporaries | peak | fits |",
           "|---|---|---|---|---|---|---|---|"]
  gb = lambda x: f"{x / 1e9:.1f} GB"
  for r in rows:
    lines.append(f"| {r['mode']} | {r['dtype']} | {r['remat']} | {r['accum']} | "
                 f"{gb(r['state_bytes'])} | {gb(r['temp_bytes'])} | {gb(r['peak_bytes'])} | "
                 f"{fits(r['peak_bytes'])} |")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--json", default="benchmarks/memory_table.json")
  parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
  parser.add_argument("--remats", nargs="+", default=["none", "full"])
  parser.add_argument("--accums", nargs="+", type=int, default=[1, 4])
  parser.add_argument("--modes", nargs="+", default=list(MODES))
  args = parser.parse_args(argv)
  rows = []
  for v in variants(args.dtypes, args.remats, args.accums):
    if v.mode not in args.modes:
      continue
    rows.append(measure(v, args.batch))
    print(f"{v.name}: peak {rows[-1]['peak_bytes'] / 1e9:.2f} GB "
          f"(compile {rows[-1]['compile_s']:.0f} s)", file=sys.stderr, flush=True)
    pathlib.Path(args.json).write_text(json.dumps({"batch": args.batch, "rows": rows}, indent=1))
  print(table(rows))
  return 0


if __name__ == "__main__":
  sys.exit(main())
