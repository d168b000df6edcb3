"""One table of every figure: what was measured, its floor, its reference/target, and a verdict."""

from __future__ import annotations

import json
import pathlib
from typing import Any

from controlvla_jax.bench import reference

Row = tuple[str, str, str, str, str]  # figure, measured, floor, reference / target, verdict


def _verdict(ok: bool | None) -> str:
  return "-" if ok is None else ("met" if ok else "MISSED")


def _quoted(kind: str, memory_tokens: int) -> str:
  q = reference.QUOTED["memory"].get(str(memory_tokens))
  return f" (quoted: {q[kind]:.0f} ms on the reference machine)" if q else ""


def train_rows(r: dict) -> list[Row]:
  ref, rows = reference.judged(r), []
  for f in r.get("train", []):
    measured = (
      f"{f['step_ms']:.0f} ms, {f['samples_per_s']:.1f} samples/s, "
      f"{f['gflops']:.0f} GFLOP/s = {f['utilization']:.0%} of matmul"
    )
    floor = f"{f['floor_ms']:.0f} ms ({f['gflop']:.0f} GFLOP at {f['matmul_gflops']:.0f} GFLOP/s)"
    target, ok = "-", None
    key = str(f["memory_tokens"])
    if ref and f["name"].startswith("paper denoiser") and key in ref["memory"]:
      ref_sps = reference.samples_per_s(ref, f["memory_tokens"], f["batch"])
      speed = f["samples_per_s"] / ref_sps
      target = (
        f"ref {ref['memory'][key]['train_ms']:.0f} ms = {ref_sps:.1f} samples/s"
        f"{_quoted('train_ms', f['memory_tokens'])}; need >= 1.0x and >= 75%: {speed:.2f}x"
      )
      ok = speed >= 1.0 and f["utilization"] >= 0.75
    rows.append((f"train {f['name']} (batch {f['batch']})", measured, floor, target, _verdict(ok)))
  return rows


def sampling_rows(r: dict) -> list[Row]:
  ref, rows = reference.judged(r), []
  for f in r.get("sampling", []):
    if "step_ms" in f:
      per_step = f["chunk_ms"] / f["steps"]
      measured = (
        f"chunk {f['chunk_ms']:.1f} ms = {per_step:.2f} ms/step "
        f"(one step alone {f['step_ms']:.2f} ms)"
      )
      floor = (
        f"{f['step_byte_floor_ms']:.2f} ms/step ({f['step_weight_mb']:.0f} MB weights); "
        f"{f['step_flop_floor_ms']:.2f} ms/step of FLOPs"
      )
      target, ok, key = "-", None, str(f["memory_tokens"])
      if ref and f["name"].startswith("paper") and key in ref["memory"]:
        ref_ms = ref["memory"][key]["denoise_step_ms"]
        share = 0.5 if f["memory_tokens"] < 100 else 0.25
        target = (
          f"ref {ref_ms:.1f} ms/step{_quoted('denoise_step_ms', f['memory_tokens'])}; "
          f"need <= {share:g}x = {share * ref_ms:.1f} ms: {per_step / ref_ms:.2f}x"
        )
        ok = per_step <= share * ref_ms
    else:
      measured, target, ok = f"chunk {f['chunk_ms']:.0f} ms", "-", None
      floor = f"{f['chunk_flop_floor_ms']:.0f} ms ({f['chunk_gflop']:.1f} GFLOP)"
    rows.append(
      (
        f"DDIM-{r.get('ddim_steps', 16)} chunk, batch 1: {f['name']}",
        measured,
        floor,
        target,
        _verdict(ok),
      )
    )
  return rows


def pipeline_rows(r: dict) -> list[Row]:
  rows = []
  train = {f["name"]: f for f in r.get("train", [])}
  for name, f in r.get("pipeline", {}).items():
    fed = train.get(f"{name} policy")  # the step these images feed
    target, ok = "-", None
    if fed:
      need = 2 * fed["samples_per_s"]
      speed = f["samples_per_s"] / fed["samples_per_s"]
      if name == "paper":
        target = f"need >= 2x the {fed['name']} step = {need:.1f} samples/s: {speed:.1f}x"
        ok = f["samples_per_s"] >= need
      else:  # no target for tiny; the ratio says whether it would feed the tiny policy
        target = f"{speed:.1f}x the {fed['name']} step (no target)"
      den = train.get("paper denoiser, 3-token memory")
      if name == "paper" and den:
        target += (
          f" (vs the paper denoiser's step: {f['samples_per_s'] / den['samples_per_s']:.1f}x)"
        )
    rows.append(
      (
        f"input pipeline, {f['image_size']} px from {f['camera']} JPEG (batch {f['batch']})",
        f"{f['samples_per_s']:.0f} samples/s",
        "-",
        target,
        _verdict(ok),
      )
    )
  return rows


def serving_rows(r: dict) -> list[Row]:
  return [
    (
      f"server round trip, {name} (1 client, loopback)",
      f"{f['round_trip']:.1f} ms",
      f"{f['infer']:.1f} ms in the jitted sampler",
      f"overhead {f['round_trip'] - f['infer']:.1f} ms, serialization {f['serialization']:.2f} ms",
      "-",
    )
    for name, f in r.get("serving", {}).items()
  ]


def memory_rows(r: dict) -> list[Row]:
  rows = []
  if "optimizer" in r:
    o = r["optimizer"]
    ob, full = o["branch"], o["full"]
    rows.append(
      (
        f"optimizer state, branch vs full ({o['config']} policy)",
        f"{ob['opt_state_bytes'] / 1e6:.1f} MB vs {full['opt_state_bytes'] / 1e6:.0f} MB",
        f"{ob['floor_bytes'] / 1e6:.1f} MB vs {full['floor_bytes'] / 1e6:.0f} MB (2 x f32 per trainable)",
        f"need >= 10x smaller: {o['ratio']:.1f}x",  # the target is the paper policy's
        _verdict(o["ratio"] >= 10 if o["config"] == "paper" else None),
      )
    )
  if "fsdp" in r:
    f = r["fsdp"]
    rows.append(
      (
        f"params per device, {f['fsdp']['devices']} devices ({f['config']} policy)",
        f"FSDP {f['fsdp']['per_device_bytes'] / 1e6:.1f} MB vs replicated "
        f"{f['replicated']['per_device_bytes'] / 1e6:.0f} MB",
        f"{f['floor_bytes'] / 1e6:.1f} MB (total / {f['fsdp']['devices']})",
        f"{f['ratio']:.2f}x smaller; {f['fsdp']['per_device_bytes'] / f['floor_bytes']:.3f}x the floor",
        "-",
      )
    )
  return rows


def rows(results: dict) -> list[Row]:
  from controlvla_jax.bench import sim  # imports the models: only where sim rows are shown

  return (
    train_rows(results)
    + sampling_rows(results)
    + pipeline_rows(results)
    + serving_rows(results)
    + memory_rows(results)
    + sim.rows(results)
  )


def table(results: dict) -> str:
  """A Markdown table (it also reads well in a terminal)."""
  head: Row = ("figure", "measured", "floor", "reference / target", "verdict")
  body = rows(results)
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  lines += ["| " + " | ".join(r) + " |" for r in body]
  return "\n".join(lines)


def machine_lines(results: dict) -> str:
  m = results.get("machine", {})
  ref = results.get("reference") or {}
  out = [
    f"machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores; jax {m.get('jax', '?')} "
    f"({m.get('backend', '?')}); f32"
  ]
  if "matmul" in m:
    out.append(
      f"JAX 2048^3 f32 matmul: {m['matmul']['gflops']:.0f} GFLOP/s (median of the run's "
      f"measurements); read bandwidth {m.get('bandwidth', {}).get('gbs', 0):.0f} GB/s"
    )
  if ref.get("source", "").startswith("measured"):
    out.append(
      f"reference: {ref['source']}; PyTorch matmul before/after "
      f"{ref['matmul_gflops_before']:.0f}/{ref['matmul_gflops_after']:.0f} GFLOP/s"
    )
  judged = reference.judged(results)
  if judged:
    out.append(f"verdicts use the reference {judged['source']}")
  out.append(
    f"load average: {m.get('load_start', 0):.1f} at start, {m.get('load_end', 0):.1f} at end"
  )
  return "\n".join(out)


def write_json(results: dict, path: str) -> None:
  p = pathlib.Path(path)
  p.parent.mkdir(parents=True, exist_ok=True)
  p.write_text(json.dumps(_plain(results), indent=1) + "\n")


def _plain(x: Any) -> Any:
  if isinstance(x, dict):
    return {str(k): _plain(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_plain(v) for v in x]
  if hasattr(x, "item"):
    return x.item()
  return x
