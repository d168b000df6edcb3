"""The action-chunk broker against a real server: which actions it executes, and when it asks."""

import numpy as np

from controlvla_client import ActionChunkBroker, PolicyClient


def _frame(make_obs, i: int) -> dict:
  """The last frame of a random observation: image [H, W, 3], proprio [D_p], masks [N, H, W]."""
  obs = make_obs(seed=i)
  return {
    "image": obs["image"][-1],
    "proprio": obs["proprio"][-1],
    "object_masks": obs["object_masks"][-1],
    "instruction": obs["instruction"],
  }


def _stack(frames: list[dict]) -> dict:
  return {
    "image": np.stack([f["image"] for f in frames]),
    "proprio": np.stack([f["proprio"] for f in frames]),
    "object_masks": np.stack([f["object_masks"] for f in frames]),
    "instruction": frames[-1]["instruction"],
  }


def test_broker_executes_actions_3_to_7_of_each_chunk_then_requeries(server, make_obs):
  frames = [_frame(make_obs, i) for i in range(12)]
  with PolicyClient(server.url) as client:
    broker = ActionChunkBroker(client, seed=100)  # offset 3, count 5
    executed = [broker.act(f) for f in frames]
    assert broker.num_queries == 3  # at steps 0, 5 and 10
    for k, step in enumerate((0, 5, 10)):
      history = [frames[max(step - 1, 0)], frames[step]]  # the first frame stands in for step -1
      chunk = client.infer(_stack(history), seed=100 + k)["targets"]  # composed with the query pose
      for j in range(min(5, 12 - step)):
        np.testing.assert_array_equal(executed[step + j], chunk[3 + j])
