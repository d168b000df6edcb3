"""The reference every figure is compared with: Diffusion Policy's PyTorch transformer denoiser.

Measured in the same run when a Python with torch is given (`benchmarks/reference_torch.py` in a
subprocess); otherwise the numbers quoted in the issue (measured on a 2-core machine of the same
kind, whose JAX matmul reached 270-280 GFLOP/s) stand in, marked "quoted".
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import tempfile

SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "reference_torch.py"

# memory tokens (with time) -> (train ms at batch 64, denoising step ms at batch 1)
QUOTED = {
  "source": "quoted",
  "matmul_gflops_before": 325.0,
  "matmul_gflops_after": 325.0,
  "jax_matmul_gflops": 275.0,
  "memory": {
    "3": {"train_ms": 897.0, "denoise_step_ms": 12.0},
    "396": {"train_ms": 8800.0, "denoise_step_ms": 42.0},
  },
}


def measure(python: str | None, repeats: int = 5) -> dict:
  """The reference timed now with `python` (which must import torch), or the quoted numbers."""
  if not python:
    return QUOTED
  with tempfile.TemporaryDirectory() as tmp:
    out = pathlib.Path(tmp) / "ref.json"
    # OpenMP's spinning barriers collapse when another process holds a core (a 3-token train
    # step took 12 s instead of 2.4 s at load 5): passive waiting is the fair setting here.
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    subprocess.run(
      [python, str(SCRIPT), "--memory", "3", "396", "--repeats", str(repeats), "--json", str(out)],
      check=True,
      capture_output=True,
      timeout=1800,
      env=env,
    )
    result = json.loads(out.read_text())
  return {"source": f"measured ({result['torch']}, {result['threads']} threads)", **result}


def scaled_quoted(jax_matmul_gflops: float) -> dict:
  """The quoted reference moved to this machine: its times x (JAX's matmul rate there / here)."""
  f = QUOTED["jax_matmul_gflops"] / jax_matmul_gflops
  memory = {k: {n: v * f for n, v in m.items()} for k, m in QUOTED["memory"].items()}
  return {
    "source": f"quoted, scaled by JAX matmul {QUOTED['jax_matmul_gflops']:.0f} -> "
    f"{jax_matmul_gflops:.0f} GFLOP/s (x{f:.2f})",
    "memory": memory,
  }


def judged(results: dict) -> dict | None:
  """The reference the verdicts use: measured in this run if it was, else the scaled quote."""
  ref = results.get("reference")
  if ref and ref.get("source", "").startswith("measured"):
    return ref
  rate = results.get("machine", {}).get("matmul", {}).get("gflops")
  return scaled_quoted(rate) if rate else ref


def samples_per_s(ref: dict, memory_tokens: int, batch: int = 64) -> float:
  return batch / (ref["memory"][str(memory_tokens)]["train_ms"] * 1e-3)
