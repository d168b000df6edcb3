"""A client written from the README alone (its wire format section: msgpack + websockets, no
controlvla_client) gets executable absolute `targets` from a server on the paper configs' path.

The server is `controlvla serve --config tiny --random-init --proprio relative`: the smallest
config with the paper config's proprio and targets path (the robot sends absolute poses and
`proprio_start`, the server turns them into the released relative proprio and composes the
reply's actions with the query pose). `--config paper` itself takes the same path (its proprio
keys are the released ones) but compiles a ViT-B/16 for minutes on a CPU.
"""

import pathlib
import re

import msgpack
import numpy as np
from websockets.sync.client import connect

ROOT = pathlib.Path(__file__).resolve().parents[2]
TOKEN = "readme-token"


# What the README says, and nothing else: arrays are {"__ndarray__", data, dtype, shape} maps,
# the 6-D rotation is the first two rows of the rotation matrix, targets are the actions composed
# with the query pose.
def arr(a):
  return {"__ndarray__": True, "data": a.tobytes(), "dtype": a.dtype.str, "shape": list(a.shape)}


def unarr(m):
  return np.frombuffer(m["data"], m["dtype"]).reshape(m["shape"])


def yaw(deg: float) -> np.ndarray:
  c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def pose(xyz, rotation, gripper: float) -> np.ndarray:
  return np.float32([*xyz, *rotation[:2].ravel(), gripper])


def matrix(rot6d: np.ndarray) -> np.ndarray:
  r1, r2 = rot6d[:3] / np.linalg.norm(rot6d[:3]), rot6d[3:6]
  r2 = r2 - r1 * (r1 @ r2)
  r2 = r2 / np.linalg.norm(r2)
  return np.stack([r1, r2, np.cross(r1, r2)])


def composed(query: np.ndarray, action: np.ndarray) -> np.ndarray:
  """The absolute pose of one relative action: T_query @ T_action."""
  r_q, r_a = matrix(query[3:9].astype(np.float64)), matrix(action[3:9].astype(np.float64))
  xyz = query[:3] + r_q @ action[:3]
  return np.concatenate([xyz, (r_q @ r_a)[:2].ravel(), action[9:]])


def readme_client_code(url: str) -> str:
  readme = (ROOT / "README.md").read_text()
  start = readme.index("### A client without this package")
  code = re.search(r"```python\n(.*?)```", readme[start:], re.S)[1]
  assert "ws://127.0.0.1:8000/" in code and "Bearer TOKEN" in code
  return code.replace("ws://127.0.0.1:8000/", url).replace("Bearer TOKEN", f"Bearer {TOKEN}")


def test_a_readme_client_gets_absolute_targets_from_a_relative_proprio_server(cli_server):
  server = cli_server(
    "--config", "tiny", "--random-init", "--proprio", "relative", "--token", TOKEN
  )
  url = server.url()

  # The README's own client, run as written (only the address and the token filled in).
  readme = {}
  exec(readme_client_code(url), readme)
  meta = readme["meta"]
  assert (meta["proprio"], meta["proprio_dim"], meta["action_space"]) == (
    "relative",
    10,
    "relative_10d",
  )
  t_a, d_a = meta["action_horizon"], meta["action_dim"]
  assert readme["targets"].shape == (t_a, d_a) and readme["targets"].dtype == np.float32

  with connect(url, additional_headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
    meta = msgpack.unpackb(ws.recv())
    t, (h, w) = meta["obs_horizon"], meta["image_size"]
    image = np.random.default_rng(0).integers(0, 256, (t, h, w, 3), dtype=np.uint8)

    def ask(frames, start=None):
      obs = {"image": arr(image), "proprio": arr(np.stack(frames)), "instruction": "pick the cube"}
      if start is not None:
        obs["proprio_start"] = arr(start)
      ws.send(msgpack.packb({"observation": obs, "seed": 7}))
      reply = msgpack.unpackb(ws.recv())
      if "error" in reply:
        return reply["error"]["type"]
      return unarr(reply["actions"]), unarr(reply["targets"])

    # proprio_start is required by a relative-proprio server (the README says so).
    home = [pose((0.40, 0.00, 0.30), yaw(0), 0.0), pose((0.42, 0.01, 0.29), yaw(10), 0.2)]
    assert ask(home) == "InvalidObservation"

    # Targets are absolute: each action composed with the query (latest) pose.
    start = pose((0.35, -0.05, 0.32), yaw(-20), 0.0)
    actions, targets = ask(home, start)
    assert actions.shape == targets.shape == (t_a, d_a)
    expected = np.stack([composed(home[-1], a) for a in actions])
    np.testing.assert_allclose(targets, expected, atol=1e-5)
    assert not np.allclose(targets[:, :3], actions[:, :3], atol=1e-2)  # not the relative chunk

    # The whole episode moved by d: the model reads the same relative proprio, so the actions
    # stay and the targets move by d, which only absolute targets do.
    d = np.float32([0.10, -0.20, 0.05, 0, 0, 0, 0, 0, 0, 0])
    moved_actions, moved_targets = ask([p + d for p in home], start + d)
    np.testing.assert_allclose(moved_actions, actions, atol=1e-4)
    np.testing.assert_allclose(
      moved_targets - targets, np.broadcast_to(d, targets.shape), atol=1e-4
    )
  assert server.stop() == 0
