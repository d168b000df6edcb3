"""The action-chunk broker's bookkeeping, against a fake policy whose actions tell their origin."""

import numpy as np
import pytest

from controlvla_client import ActionChunkBroker


class FakeClient:
  """Query q answers actions[i] = 100 q + i (every dimension), and remembers what it was sent."""

  metadata = {"obs_horizon": 2, "action_horizon": 16}

  def __init__(self):
    self.sent, self.seeds = [], []

  def infer(self, observation, seed=None):
    self.sent.append(observation)
    self.seeds.append(seed)
    q = len(self.sent) - 1
    return {"actions": np.repeat(100.0 * q + np.arange(16, dtype=np.float32)[:, None], 3, axis=1)}


def _frame(i: int) -> dict:
  return {
    "image": np.full((4, 4, 3), i, np.uint8),
    "proprio": np.full(3, i, np.float32),
    "instruction": f"step {i}",
  }


def test_default_executes_actions_3_to_7_then_requeries_with_the_last_two_frames():
  client = FakeClient()
  broker = ActionChunkBroker(client, seed=9)
  executed = [broker.act(_frame(i))[0] for i in range(12)]
  assert executed == [3, 4, 5, 6, 7, 103, 104, 105, 106, 107, 203, 204]
  assert client.seeds == [9, 10, 11]
  assert [o["image"][:, 0, 0, 0].tolist() for o in client.sent] == [[0, 0], [4, 5], [9, 10]]
  assert [o["proprio"][:, 0].tolist() for o in client.sent] == [[0, 0], [4, 5], [9, 10]]
  assert client.sent[1]["instruction"] == "step 5" and "object_masks" not in client.sent[0]


def test_offset_and_count_are_configurable_and_reset_starts_over():
  client = FakeClient()
  broker = ActionChunkBroker(client, offset=0, count=16)
  assert [broker.act(_frame(i))[0] for i in range(17)] == list(range(16)) + [100]
  broker.reset()
  assert broker.act(_frame(0))[0] == 200 and client.sent[-1]["image"][:, 0, 0, 0].tolist() == [0, 0]
  assert client.seeds == [None] * 3


@pytest.mark.parametrize("offset,count", [(-1, 5), (3, 0), (12, 5)])
def test_impossible_offset_or_count_is_refused(offset, count):
  with pytest.raises(ValueError):
    ActionChunkBroker(FakeClient(), offset=offset, count=count)


def test_temporal_ensemble_weights_the_oldest_prediction_most():
  decay = 0.5
  broker = ActionChunkBroker(FakeClient(), ensemble_decay=decay)
  got = [broker.act(_frame(i))[0] for i in range(14)]
  w1, w2 = np.exp(-decay), np.exp(-2 * decay)
  np.testing.assert_allclose(got[:5], [3, 4, 5, 6, 7], rtol=1e-6)  # one chunk covers these
  np.testing.assert_allclose(got[5], (8 + w1 * 103) / (1 + w1), rtol=1e-6)
  np.testing.assert_allclose(got[10], (13 + w1 * 108 + w2 * 203) / (1 + w1 + w2), rtol=1e-6)
  # Step 13 lies past chunk 0 (it covers steps 0..12), so only chunks 1 and 2 count.
  np.testing.assert_allclose(got[13], (111 + w1 * 206) / (1 + w1), rtol=1e-6)


def test_run_keeps_the_control_rate_and_counts_overruns():
  now = [0.0]
  client = FakeClient()
  slow_infer = client.infer

  def infer(observation, seed=None):  # each query costs 0.25 s, longer than a 0.1 s period
    now[0] += 0.25
    return slow_infer(observation, seed)

  client.infer = infer
  broker = ActionChunkBroker(client)
  applied, sleeps = [], []

  def sleep(s):
    sleeps.append(s)
    now[0] += s

  overruns = broker.run(
    lambda: _frame(0),
    applied.append,
    num_steps=10,
    control_hz=10.0,
    clock=lambda: now[0],
    sleep=sleep,
  )
  assert len(applied) == 10 and overruns == 2  # the two query steps
  np.testing.assert_allclose(sleeps, [0.1] * 8)
  np.testing.assert_allclose(now[0], 2 * 0.25 + 8 * 0.1)


class StrideClient(FakeClient):
  """A policy trained on frames 2 steps apart with the released (relative) proprio."""

  metadata = {"obs_horizon": 2, "action_horizon": 16, "frame_stride": 2, "proprio": "relative"}


def test_stride_2_sends_frames_2_apart_and_interpolates_between_actions():
  client = StrideClient()
  broker = ActionChunkBroker(client, offset=0, count=4)
  executed = [broker.act(_frame(i))[0] for i in range(10)]
  # Each chunk action covers 2 control steps; between two actions the target is interpolated.
  assert executed == [0, 0.5, 1, 1.5, 2, 2.5, 3, 3.5, 100, 100.5]
  assert len(client.sent) == 2  # a query every count * stride = 8 steps
  assert client.sent[1]["image"][:, 0, 0, 0].tolist() == [6, 8]  # steps 6 and 8, 2 apart
  assert client.sent[0]["image"][:, 0, 0, 0].tolist() == [0, 0]  # the first frame stands in
  for sent in client.sent:  # the episode's first pose, for the relative proprio
    assert sent["proprio_start"].tolist() == [0, 0, 0]
  broker.reset()
  broker.act(_frame(5))
  assert client.sent[-1]["proprio_start"].tolist() == [5, 5, 5]


def test_object_prompts_are_forwarded_with_episode_start_on_each_episodes_first_request():
  client = FakeClient()
  broker = ActionChunkBroker(client, offset=0, count=4)
  prompt = ["red cube", "blue bowl"]
  for i in range(5):
    broker.act({**_frame(i), "object_prompt": prompt})
  broker.reset()
  broker.act({**_frame(0), "object_prompt": prompt})
  assert [s["object_prompt"] for s in client.sent] == [prompt] * 3
  assert [s["episode_start"] for s in client.sent] == [True, False, True]


@pytest.mark.parametrize(
  "obs_horizon,stride,count", [(2, 1, 8), (2, 1, 5), (3, 2, 3), (1, 1, 4), (4, 1, 2)]
)
def test_reads_frame_names_exactly_the_frames_that_go_into_requests(obs_horizon, stride, count):
  class Client(FakeClient):
    metadata = {"obs_horizon": obs_horizon, "action_horizon": 16, "frame_stride": stride}

  client = Client()
  broker = ActionChunkBroker(client, offset=0, count=count)
  predicted = []
  for i in range(40):
    predicted.append(broker.reads_frame())
    assert broker.reads_frame(i) == predicted[-1]
    broker.act(_frame(i))
  sent = {int(v) for o in client.sent for v in o["image"][:, 0, 0, 0]}
  last_query = (len(client.sent) - 1) * count * stride  # later frames wait for a later query
  assert {i for i, r in enumerate(predicted) if r and i <= last_query} == sent
  if (obs_horizon, stride, count) == (2, 1, 8):  # the evaluation's setting: two frames in eight
    assert sorted(sent) == [0, 7, 8, 15, 16, 23, 24, 31, 32]
