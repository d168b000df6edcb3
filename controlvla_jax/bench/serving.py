"""Server round trip against a real server subprocess (`controlvla serve` on a free port), one
client on loopback: what `controlvla bench` and benchmarks/serve_latency.py report, and the
server-process helpers the load test (benchmarks/serve_load.py) shares."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from controlvla_client import PolicyClient, wire


def start_server(
  serve_args: list[str], timeout_s: float = 600, output: list[str] | None = None
) -> tuple[subprocess.Popen, str]:
  """Runs `controlvla serve ... --port 0` and returns it with its URL once the port is open.
  `output`, when given, gets every line the server writes, as it comes."""
  env = {"JAX_PLATFORMS": "cpu", **os.environ}
  proc = subprocess.Popen(
    [sys.executable, "-m", "controlvla_jax.cli", "serve", *serve_args, "--port", "0"],
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
    env=env,
  )
  lines: queue.Queue = queue.Queue()
  # Drain the server's output all along, so its pipe never fills up.
  keep = output.append if output is not None else lambda line: None
  drain = lambda: [*((lines.put(x), keep(x)) for x in proc.stdout), lines.put(None)]
  threading.Thread(target=drain, daemon=True).start()
  while (line := lines.get(timeout=timeout_s)) is not None:
    sys.stderr.write(f"  [server] {line}")
    if m := re.search(r"serving \S+ on (ws://\S+)", line):
      return proc, m.group(1)
  raise RuntimeError(f"the server did not come up (exit code {proc.wait()})")


def stop_server(proc: subprocess.Popen) -> int:
  proc.send_signal(signal.SIGTERM)
  return proc.wait(timeout=60)


def observation(metadata: dict, seed: int) -> dict:
  """A random observation of the shapes the server announced."""
  r = np.random.default_rng(seed)
  t, (h, w) = metadata["obs_horizon"], metadata["image_size"]
  obs = {
    "image": r.integers(0, 256, (t, h, w, 3), dtype=np.uint8),
    "proprio": r.standard_normal((t, metadata["proprio_dim"])).astype(np.float32),
    "instruction": "put the marker in the cup",
  }
  if metadata["uses_object_branch"]:
    obs["object_masks"] = (r.random((t, metadata["num_objects"], h, w)) < 0.2).astype(np.uint8)
  return obs


def _timed(fn, *args) -> tuple[object, float]:
  start = time.perf_counter()
  out = fn(*args)
  return out, (time.perf_counter() - start) * 1e3


def measure(
  config: str,
  requests: int,
  camera: tuple[int, int] | None,
  object_branch: bool,
  serve_args: tuple[str, ...] = (),
) -> dict:
  serve_args = (
    ["--config", config, "--random-init"] + ["--object-branch"] * object_branch + list(serve_args)
  )
  proc, url = start_server(serve_args)
  try:
    with PolicyClient(url, timeout=300) as client:
      meta = dict(client.metadata)
      if camera is not None:  # send camera-sized frames and let the server resize them
        meta["image_size"] = list(camera)
      obs = observation(meta, seed=0)
      for i in range(3):
        client.infer(obs, seed=i)
      rows = []
      for i in range(requests):
        reply, round_trip = _timed(client.infer, obs, i)
        request = {"observation": obs, "seed": i}
        payload, pack_req = _timed(wire.pack, request)
        _, unpack_req = _timed(wire.unpack, payload)
        reply_bytes, pack_rep = _timed(wire.pack, reply)
        _, unpack_rep = _timed(wire.unpack, reply_bytes)
        rows.append(
          (
            round_trip,
            reply["timing"]["infer_ms"],
            reply["timing"]["server_ms"],
            pack_req + unpack_req + pack_rep + unpack_rep,
            len(payload),
          )
        )
  finally:
    stop_server(proc)
  rt, infer, server, ser, size = np.median(np.array(rows), axis=0)
  return {
    "config": config + ("+objects" if object_branch else ""),
    "round_trip": rt,
    "infer": infer,
    "server": server,
    "serialization": ser,
    "share": ser / rt,
    "request_kb": size / 1024,
    "image": "x".join(map(str, meta["image_size"])),
  }


def run(configs: list[str], requests: int) -> dict:
  """{config: medians in ms of round trip, infer, server, serialization} at the model's image size."""
  return {c: measure(c, requests, None, False) for c in configs}
