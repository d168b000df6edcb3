"""One round trip of the robot client against a running server, as a robot computer makes it.

  python scripts/client_round_trip.py ws://127.0.0.1:PORT/

Run with the Python of an environment that has only `controlvla-client` in it (as
scripts/client_fresh_venv.sh and tests/client/test_fresh_venv.py do): it imports nothing of the
project, and says so by listing which of JAX, TensorFlow and controlvla_jax that Python could
import. Prints one JSON line: the NumPy version, where the client was imported from, the reply's
shape and dtype, /healthz, and whether a broker's first step equals the reply to the same
observation and seed.
"""

import argparse
import importlib.util
import json

import numpy as np

import controlvla_client
from controlvla_client import ActionChunkBroker, PolicyClient


def main(url: str) -> dict:
  with PolicyClient(url) as client:
    meta = client.metadata
    t, (h, w) = meta["obs_horizon"], meta["image_size"]
    frame = {
      "image": np.zeros((h, w, 3), np.uint8),
      "proprio": np.random.default_rng(0).uniform(-1, 1, meta["proprio_dim"]).astype("<f4"),
      "instruction": "open the drawer",
    }
    obs = {
      "image": np.stack([frame["image"]] * t),
      "proprio": np.stack([frame["proprio"]] * t),
      "instruction": frame["instruction"],
    }
    reply = client.infer(obs, seed=0)
    actions = reply["actions"]
    broker = ActionChunkBroker(client, seed=0)  # its first query repeats this one
    steps = [broker.act(frame) for _ in range(6)]
    handed_out = reply.get("targets", actions)[broker.offset]
    return {
      "numpy": np.__version__,
      "client_file": controlvla_client.__file__,
      "found": [m for m in ("jax", "tensorflow", "controlvla_jax") if importlib.util.find_spec(m)],
      "actions": [list(actions.shape), actions.dtype.str],
      "health": client.health(),
      "queries": broker.num_queries,
      "same_first_chunk": bool((steps[0] == handed_out).all()),
      "meta": meta,
    }


if __name__ == "__main__":
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("url", help="the server, e.g. ws://127.0.0.1:8000/")
  print(json.dumps(main(parser.parse_args().url)))
