"""The client must import and run on a robot computer without JAX, Flax or TensorFlow."""

import pathlib
import subprocess
import sys

_CHECK = r"""
import importlib.abc, sys

class Refuse(importlib.abc.MetaPathFinder):
  def find_spec(self, name, path=None, target=None):
    if name.split(".")[0] in ("jax", "jaxlib", "flax", "tensorflow", "optax", "cv2"):
      raise ImportError(f"the client imported {name}")

sys.meta_path.insert(0, Refuse())
import numpy as np
import controlvla_client as client
from controlvla_client import broker, connection, realtime, wire
assert client.unpack(client.pack({"a": np.arange(3)}))["a"].tolist() == [0, 1, 2]
frame = {"image": np.zeros((4, 4, 3), np.uint8), "proprio": np.zeros(10, np.float32),
         "instruction": "x"}

class Instant:
  metadata = {"obs_horizon": 2, "action_horizon": 16}

  def infer(self, observation, seed=None, **prefix):
    return {"actions": np.zeros((16, 10), np.float32)}

with client.AsyncChunkBroker(Instant(), execution="rtc") as rtc:
  assert [rtc.act(frame).shape for _ in range(3)] == [(10,)] * 3  # runs on the request thread
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "flax", "tensorflow"))
assert not heavy, heavy
assert not any(m.startswith("controlvla_jax") for m in sys.modules), "it imported the project"
ours = sorted(m for m in sys.modules if m.startswith("controlvla_client"))
assert ours == ["controlvla_client", "controlvla_client.broker", "controlvla_client.connection",
                "controlvla_client.history", "controlvla_client.poses",
                "controlvla_client.realtime", "controlvla_client.wire"], ours
print("ok")
"""


def test_importing_the_client_pulls_in_no_jax_or_tensorflow():
  root = pathlib.Path(__file__).resolve().parents[2]
  out = subprocess.run(
    [sys.executable, "-c", _CHECK], cwd=root, capture_output=True, text=True, timeout=60
  )
  assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
