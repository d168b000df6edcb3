"""Memory of a training step without running it: what it holds, counted from the program.

Two measures of the paper policy's fine-tuning step (object branch; nothing is allocated):
  estimate  the train state (parameters, AdamW mu/nu and the EMA, from jax.eval_shape), the batch,
            the gradients (and the accumulator with grad_accum), the activations the backward pass
            keeps (jax's saved_residuals of the loss at the micro-batch size: the outputs of
            operations, not the parameters or the batch, which are counted already), and one
            layer's activations as the transient of running a layer (a frozen ViT's forward, a
            remat'd layer's recomputation). This follows the program JAX hands to XLA, so it
            holds on any backend.
  compiled  XLA's buffer assignment of the compiled step on this backend (arguments + outputs -
            donated aliases + temporaries). On XLA:CPU it tracks the estimate without remat, but
            its scheduler does not exploit rematerialization (a remat'd MLP stack compiled for CPU
            holds more temporaries, not fewer, measured here): the remat rows rest on the estimate,
            and benchmarks/device.sh compiles the same steps for the GPU.

  python -m controlvla_jax.bench.memory_table --json benchmarks/memory_table.json
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import itertools
import json
import math
import pathlib
import re
import sys
import time

import jax
from flax import nnx
from jax.ad_checkpoint import print_saved_residuals

from controlvla_jax import config as config_lib, keys, provenance
from controlvla_jax.bench import timing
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
    model=model,
    finetune=config_lib.FinetuneConfig(mode=v.mode),
    data=config_lib.DataConfig(batch_size=batch),
    train=config_lib.TrainConfig(steps=1000, grad_accum=v.accum),
  )


def compiled_step(cfg):
  """The jitted train step compiled on abstract state and batch (no parameter is allocated)."""
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = state_lib.abstract_state(cfg, setup)
  batch = cfg.model.fake_batch(cfg.data.batch_size)
  batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), batch)
  return step_lib.jit_train_step(cfg, setup).lower(state, batch).compile(), state


def _bytes(tree) -> int:
  return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


# Bytes per element of the dtypes `print_saved_residuals` names (jax's short names).
_SHORT_DTYPE_BYTES = {"bool": 1, "bf16": 2, "key<fry>": 8}


def _short_bytes(dtype: str) -> int:
  """'f32' -> 4, 'bf16' -> 2, 'i8' -> 1, 'key<fry>' -> 8 (a threefry key is two uint32 words)."""
  if dtype in _SHORT_DTYPE_BYTES:
    return _SHORT_DTYPE_BYTES[dtype]
  return int(re.fullmatch(r"[fiuc](\d+)", dtype).group(1)) // 8


def residual_bytes(cfg, setup, state, micro: int) -> int:
  """Bytes of the activations the backward pass of one micro-batch keeps (operation outputs;
  the trainable parameters, frozen parameters and batch they also keep are counted elsewhere).
  Read from `print_saved_residuals` (jax.ad_checkpoint), JAX's public view of them: one line per
  residual, its shape and dtype, then why it is kept ("output of ..." or "from the argument")."""
  batch = jax.tree.map(
    lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), cfg.model.fake_batch(micro)
  )
  printed = io.StringIO()

  def outer(frozen, trainable, batch):
    k = keys.per_sample(jax.random.key(0), micro)
    loss = lambda tr: nnx.merge(setup.graphdef, tr, frozen).compute_loss(batch, k)
    with contextlib.redirect_stdout(printed):
      print_saved_residuals(loss, trainable)
    return 0

  jax.eval_shape(outer, state.frozen, state.trainable, batch)
  total = 0
  for line in printed.getvalue().splitlines():
    dtype, dims, why = re.fullmatch(r"(\S+?)\[([\d,]*)\] (.*)", line).groups()
    if why.startswith("output of"):
      total += math.prod(int(d) for d in dims.split(",") if d) * _short_bytes(dtype)
  return total


def layer_bytes(v: Variant, batch: int, model: mc.PolicyConfig | None = None) -> int:
  """One layer's activations at `batch` (v's dtype): what the backward keeps of the whole policy
  trained in full without remat, per ViT block and decoder layer. The transient of running one
  layer: a frozen ViT's forward, a remat'd layer's recomputation, a layer's gradient buffers."""
  plain = experiment(Variant("full", v.dtype), batch, model)
  setup = state_lib.build(plain, "finetune", sharding.make_mesh(1))
  state = state_lib.abstract_state(plain, setup)
  return residual_bytes(plain, setup, state, batch) // (
    plain.model.denoiser.depth + plain.model.vision.depth
  )


def estimate(
  v: Variant, batch: int, model: mc.PolicyConfig | None = None, workspace: int | None = None
) -> dict:
  """The program's own count (module docstring), per part; `workspace` is layer_bytes at the
  micro-batch (computed when not given)."""
  cfg = experiment(v, batch, model)
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = state_lib.abstract_state(cfg, setup)
  micro = batch // v.accum
  residuals = residual_bytes(cfg, setup, state, micro)
  workspace = layer_bytes(v, micro, model) if workspace is None else workspace
  grads = _bytes(state.trainable) * (2 if v.accum > 1 else 1)
  batch_bytes = _bytes(cfg.model.fake_batch(batch))
  parts = {
    "state_bytes": _bytes(state),
    "trainable_bytes": _bytes(state.trainable),
    "optimizer_bytes": _bytes(state.opt_state),
    "batch_bytes": batch_bytes,
    "gradient_bytes": grads,
    "residual_bytes": residuals,
    "workspace_bytes": workspace,
  }
  return {
    **dataclasses.asdict(v),
    "batch": batch,
    **parts,
    "estimate_bytes": parts["state_bytes"] + batch_bytes + grads + residuals + workspace,
  }


def measure(v: Variant, batch: int, model: mc.PolicyConfig | None = None) -> dict:
  start = time.perf_counter()
  compiled, state = compiled_step(experiment(v, batch, model))
  m = compiled.memory_analysis()
  nbytes = lambda tree: sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))
  peak = (
    m.argument_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes + m.temp_size_in_bytes
  )
  return {
    **dataclasses.asdict(v),
    "batch": batch,
    "backend": jax.default_backend(),
    "argument_bytes": m.argument_size_in_bytes,
    "output_bytes": m.output_size_in_bytes,
    "alias_bytes": m.alias_size_in_bytes,
    "temp_bytes": m.temp_size_in_bytes,
    "peak_bytes": peak,
    "state_bytes": nbytes(state),
    "trainable_bytes": nbytes(state.trainable),
    "optimizer_bytes": nbytes(state.opt_state),
    "compile_s": time.perf_counter() - start,
    "load": timing.load_average(),
  }


def variants(
  dtypes=("float32", "bfloat16"), remats=("none", "full"), accums=(1, 4)
) -> list[Variant]:
  return [Variant(m, d, r, a) for m, d, r, a in itertools.product(MODES, dtypes, remats, accums)]


def fits(peak_bytes: float) -> str:
  """The smallest of the CARDS_GB cards whose memory holds the step (a 10% margin for the
  runtime and fragmentation), or "> 80 GB"."""
  for gb in CARDS_GB:
    if peak_bytes * 1.1 <= gb * 1e9:
      return f"{gb} GB"
  return f"> {CARDS_GB[-1]} GB"


def table(rows: list[dict], compiled: dict | None = None) -> str:
  """Markdown: one row per variant; `compiled` maps Variant names to XLA's peak bytes."""
  compiled = compiled or {}
  lines = [
    "| mode | compute | remat | accum | state | activations kept | estimate | XLA:CPU compiled "
    "| fits |",
    "|---|---|---|---|---|---|---|---|---|",
  ]
  gb = lambda x: f"{x / 1e9:.1f} GB"
  for r in rows:
    name = Variant(r["mode"], r["dtype"], r["remat"], r["accum"]).name
    xla = gb(compiled[name]) if name in compiled else "-"
    lines.append(
      f"| {r['mode']} | {r['dtype']} | {r['remat']} | {r['accum']} | "
      f"{gb(r['state_bytes'])} | {gb(r['residual_bytes'])} | "
      f"{gb(r['estimate_bytes'])} | {xla} | {fits(r['estimate_bytes'])} |"
    )
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--json", default="benchmarks/memory_table.json")
  parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
  parser.add_argument("--remats", nargs="+", default=["none", "full"])
  parser.add_argument("--accums", nargs="+", type=int, default=[1, 4])
  parser.add_argument("--modes", nargs="+", default=list(MODES))
  parser.add_argument(
    "--compile",
    nargs="*",
    default=["full,float32,none,1", "full,bfloat16,none,1", "branch,float32,none,1"],
    help="variants (mode,dtype,remat,accum) also compiled for XLA's own count",
  )
  args = parser.parse_args(argv)

  rows, compiled, layers = [], [], {}
  machine = {**provenance.machine(), "load_start": timing.load_average()}
  save = lambda: pathlib.Path(args.json).write_text(
    json.dumps(
      {"machine": machine, "batch": args.batch, "rows": rows, "compiled": compiled}, indent=1
    )
    + "\n"
  )
  for v in variants(args.dtypes, args.remats, args.accums):
    if v.mode in args.modes:
      key = (v.dtype, args.batch // v.accum)
      if key not in layers:
        layers[key] = layer_bytes(v, key[1])
      rows.append(estimate(v, args.batch, workspace=layers[key]))
      print(
        f"{v.name}: estimate {rows[-1]['estimate_bytes'] / 1e9:.2f} GB", file=sys.stderr, flush=True
      )
      save()
  for spec in args.compile:
    mode, dtype, remat, accum = spec.split(",")
    compiled.append(measure(Variant(mode, dtype, remat, int(accum)), args.batch))
    print(
      f"{spec}: compiled {compiled[-1]['peak_bytes'] / 1e9:.2f} GB "
      f"(compile {compiled[-1]['compile_s']:.0f} s)",
      file=sys.stderr,
      flush=True,
    )
    save()
  machine["load_end"] = timing.load_average()
  save()
  names = {
    Variant(c["mode"], c["dtype"], c["remat"], c["accum"]).name: c["peak_bytes"] for c in compiled
  }
  print(table(rows, names))
  return 0


if __name__ == "__main__":
  sys.exit(main())
