"""Where a result was made: the machine (CPU model, cores, the flags that decide bf16 speed, JAX's
backend and devices) and the versions of the packages that decide its numbers. Benchmarks and the
study's kept priors record both; a leaf module that imports nothing of the package."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata


def machine() -> dict:
  """The CPU, its cores and flags (`lscpu`), and JAX's version, backend and device count."""
  import jax  # a second to import: a record that needs no JAX (`versions`) does not pay for it

  cpu = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as f:
      cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
  except (OSError, StopIteration):
    pass
  return {
    "cpu": cpu,
    "cores": os.cpu_count(),
    "jax": jax.__version__,
    "backend": jax.default_backend(),
    "devices": len(jax.devices()),
    **lscpu(),
  }


def lscpu() -> dict:
  """`lscpu`'s model name and the flags that decide bf16 speed (avx512_bf16, amx_bf16)."""
  try:
    text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
  except (OSError, subprocess.SubprocessError):
    return {}
  fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
  flags = fields.get("Flags", "").split()
  return {
    "lscpu_model": fields.get("Model name", "").strip(),
    "lscpu_flags": [
      f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in flags
    ],
  }


NUMERICS = (
  "jax",
  "jaxlib",
  "flax",
  "optax",
  "orbax-checkpoint",
  "numpy",
  "tensorflow-cpu",
  "tensorflow-datasets",
  "mujoco",
  "metaworld",
  "opencv-python-headless",
  "pillow",
)


def versions(names: tuple[str, ...] = NUMERICS) -> dict:
  """The installed versions of the packages that decide a run's numbers (None: not installed):
  with `machine()`, what a result that is to be repeated elsewhere must record."""
  out = {}
  for name in names:
    try:
      out[name] = metadata.version(name)
    except metadata.PackageNotFoundError:
      out[name] = None
  return out
