"""Server round trip: `benchmarks/serve_latency.py`'s measurement (a real server subprocess, one
client on loopback), reused rather than rewritten."""

from __future__ import annotations

import importlib
import pathlib
import sys

BENCHMARKS_DIR = pathlib.Path(__file__).resolve().parents[2] / "benchmarks"


def serve_latency():
  """The `serve_latency` module of the source tree (it imports its sibling `serve_load`)."""
  if not (BENCHMARKS_DIR / "serve_latency.py").exists():
    raise FileNotFoundError(
      f"benchmarks/serve_latency.py is not next to the package ({BENCHMARKS_DIR})"
    )
  if str(BENCHMARKS_DIR) not in sys.path:
    sys.path.insert(0, str(BENCHMARKS_DIR))
  return importlib.import_module("serve_latency")


def run(configs: list[str], requests: int) -> dict:
  """{config: medians in ms of round trip, infer, server, serialization} at the model's image size."""
  module = serve_latency()
  return {c: module.measure(c, requests, None, False) for c in configs}
