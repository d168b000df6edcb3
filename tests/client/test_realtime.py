"""The asynchronous broker against fake policies: time alignment, holding, prefixes, no waiting."""

import concurrent.futures
import threading

import numpy as np
import pytest

from controlvla_client import ActionChunkBroker, AsyncChunkBroker
from controlvla_jax.data import actions as actions_lib


class FakeClient:
  """Query q answers actions[i] = 100 q + i (every dimension); remembers what it was sent."""

  def __init__(self, horizon=16, dim=3, **meta):
    self.metadata = {"obs_horizon": 2, "action_horizon": horizon, **meta}
    self.dim, self.sent, self.kwargs = dim, [], []

  def infer(self, observation, seed=None, **prefix):
    self.sent.append(observation)
    self.kwargs.append({"seed": seed, **prefix})
    q = len(self.sent) - 1
    chunk = 100.0 * q + np.arange(self.metadata["action_horizon"], dtype=np.float32)
    return {"actions": np.repeat(chunk[:, None], self.dim, axis=1)}


class Unfinished(concurrent.futures.Future):
  """A future whose result() fails instead of blocking: the broker must never wait for one."""

  def result(self, timeout=None):
    assert self.done(), "the broker waited for a reply that had not arrived"
    return super().result(timeout)


class StepExecutor:
  """Runs a request at once but lets its reply arrive `delay` ticks (control steps) later."""

  def __init__(self, delay):
    self.delay, self._due = delay, []

  def submit(self, fn, *args, **kwargs):
    future, value = Unfinished(), fn(*args, **kwargs)
    self._due.append([self.delay, future, value])
    self._release()
    return future

  def tick(self):
    for item in self._due:
      item[0] -= 1
    self._release()

  def _release(self):
    for _, future, value in [d for d in self._due if d[0] <= 0]:
      future.set_result(value)
    self._due = [d for d in self._due if d[0] > 0]


def _frame(i, dim=3):
  return {
    "image": np.full((4, 4, 3), i, np.uint8),
    "proprio": np.full(dim, -i, np.float32),
    "instruction": "go",
  }


def _drive(broker, executor, steps, dim=3):
  out = []
  for i in range(steps):
    out.append(broker.act(_frame(i, dim)))
    executor.tick()
  return out


def test_sync_without_delay_is_the_synchronous_broker():
  sync_client, plain_client, executor = FakeClient(), FakeClient(), StepExecutor(0)
  sync = AsyncChunkBroker(sync_client, execution="sync", count=8, seed=3, executor=executor)
  plain = ActionChunkBroker(plain_client, offset=0, count=8, seed=3)
  got = _drive(sync, executor, 30)
  want = [plain.act(_frame(i)) for i in range(30)]
  np.testing.assert_array_equal(got, want)
  assert [k["seed"] for k in sync_client.kwargs] == [3, 4, 5, 6] and sync.held_steps == 0


def test_async_aligns_a_late_chunk_by_time_and_holds_only_before_the_first():
  client, executor = FakeClient(), StepExecutor(3)
  broker = AsyncChunkBroker(client, execution="async", trigger=8, executor=executor)
  got = [a[0] for a in _drive(broker, executor, 22)]
  # Steps 0-2 hold the current pose (proprio -i at step 0); query 1 goes out at position 8
  # (step 8) and arrives at step 11, where its position is 3; query 2 at step 16, in at 19.
  assert got == [
    0,
    0,
    0,
    3,
    4,
    5,
    6,
    7,
    8,
    9,
    10,
    103,
    104,
    105,
    106,
    107,
    108,
    109,
    110,
    203,
    204,
    205,
  ]
  assert broker.held_steps == 3 and list(broker.delays) == [3, 3, 3]
  assert [float(j[0]) for j in broker.seam_jumps] == [103 - 10, 203 - 110]


def test_sync_holds_the_last_target_while_it_waits():
  client, executor = FakeClient(), StepExecutor(2)
  broker = AsyncChunkBroker(client, execution="sync", count=4, executor=executor)
  got = [a[0] for a in _drive(broker, executor, 14)]
  assert got == [0, 0, 0, 1, 2, 3, 3, 3, 100, 101, 102, 103, 103, 103]
  assert broker.held_steps == 2 + 2 + 2 and [float(j[0]) for j in broker.seam_jumps] == [97]


def test_a_reply_later_than_the_trigger_leaves_the_robot_holding_not_waiting():
  client, executor = FakeClient(), StepExecutor(6)
  broker = AsyncChunkBroker(client, execution="async", trigger=3, executor=executor)
  got = [a[0] for a in _drive(broker, executor, 26)]
  # Chunk 0 runs at step 6 from position 6; at position 13 (step 13) query 1 goes out; the
  # chunk runs out after position 15, the robot holds 15 until query 1 arrives at step 19.
  assert got[6:16] == list(range(6, 16)) and got[16:19] == [15, 15, 15] and got[19] == 106


def test_the_control_loop_never_waits_for_a_slow_server():
  release, entered = threading.Event(), threading.Event()

  class Slow(FakeClient):
    def infer(self, observation, seed=None, **prefix):
      if len(self.sent) == 1:  # the second request hangs until the test releases it
        entered.set()
        assert release.wait(timeout=600), "never released"
      return super().infer(observation, seed, **prefix)

  class FirstInline:
    """The first request answers at once (the robot starts moving); the rest run on a thread."""

    def __init__(self):
      self.pool, self.calls = concurrent.futures.ThreadPoolExecutor(1), 0

    def submit(self, fn, *args, **kwargs):
      self.calls += 1
      if self.calls > 1:
        return self.pool.submit(fn, *args, **kwargs)
      future = concurrent.futures.Future()
      future.set_result(fn(*args, **kwargs))
      return future

  executor, now, applied = FirstInline(), [0.0], []

  def apply(action):
    applied.append(action)
    if len(applied) == 9:  # step 8 sent the second request: wait until it hangs in the server
      assert entered.wait(timeout=600)

  def sleep(dt):  # the injected clock moves only when the loop sleeps
    now[0] += dt

  broker = AsyncChunkBroker(Slow(), execution="async", trigger=8, executor=executor)
  try:
    overruns = broker.run(
      lambda: _frame(len(applied)),
      apply,
      num_steps=40,
      control_hz=10.0,
      clock=lambda: now[0],
      sleep=sleep,
    )
    assert not release.is_set()  # steps 9-39 ran while the request hung
  finally:
    release.set()
    executor.pool.shutdown(wait=True)
  assert overruns == 0 and now[0] == pytest.approx(4.0)
  assert [a[0] for a in applied] == list(range(16)) + [15] * 24  # then it holds the last one
  assert broker.held_steps == 24


def test_rtc_sends_the_running_chunk_as_the_prefix_in_the_replys_units():
  meta = {"action_space": "relative_10d"}
  client, executor = TargetClient(**meta), StepExecutor(2)
  broker = AsyncChunkBroker(client, execution="rtc", trigger=8, executor=executor)
  frames = [_pose_frame(i) for i in range(12)]
  for f in frames:
    broker.act(f)
    executor.tick()
  assert "action_prefix" not in client.kwargs[0]  # nothing runs yet at the first query
  second = client.kwargs[1]  # sent at step 8, chunk 0 at position 8: its positions 8..15
  assert second["prefix_mode"] == "soft" and second["prefix_frozen"] == 2  # the delay seen
  query_pose = frames[8]["proprio"]
  back = actions_lib.absolute_targets(query_pose, second["action_prefix"], "relative_10d")
  np.testing.assert_allclose(back, client.targets[0][8:16], atol=1e-5)


def test_rtc_hard_sends_only_the_frozen_actions():
  client, executor = TargetClient(action_space="relative_10d"), StepExecutor(3)
  broker = AsyncChunkBroker(
    client, execution="rtc", prefix_mode="hard", trigger=8, executor=executor
  )
  for i in range(12):
    broker.act(_pose_frame(i))
    executor.tick()
  assert client.kwargs[1]["prefix_mode"] == "hard" and len(client.kwargs[1]["action_prefix"]) == 3
  assert "prefix_frozen" not in client.kwargs[1]


def test_reset_drops_a_reply_of_the_previous_episode():
  client, executor = FakeClient(), StepExecutor(2)
  broker = AsyncChunkBroker(client, execution="async", executor=executor)
  broker.act(_frame(0))
  broker.reset()  # query 0 is still in flight
  executor.tick()
  got = [a[0] for a in _drive(broker, executor, 6)]
  # Step 0 of the new episode finds query 0 in and drops it, holding the pose it starts from;
  # query 1 goes out at step 1 and arrives at step 3, at its position 2.
  assert got == [0, 0, 0, 102, 103, 104] and len(client.sent) == 2


def test_object_prompts_are_forwarded_with_episode_start_on_the_first_request():
  client, executor = FakeClient(), StepExecutor(0)
  broker = AsyncChunkBroker(client, execution="async", trigger=8, executor=executor)
  prompt = ["red cube", "blue bowl"]
  _ = [broker.act({**_frame(i), "object_prompt": prompt}) for i in range(9)]
  assert [s["object_prompt"] for s in client.sent] == [prompt, prompt]
  assert [s["episode_start"] for s in client.sent] == [True, False]


@pytest.mark.parametrize(
  "kw",
  [
    {"execution": "later"},
    {"prefix_mode": "medium"},
    {"trigger": 0},
    {"trigger": 16},
    {"count": 0},
  ],
)
def test_impossible_settings_are_refused(kw):
  with pytest.raises(ValueError):
    AsyncChunkBroker(FakeClient(), **kw)


class TargetClient(FakeClient):
  """Replies with relative actions and their targets composed with the query pose, as the
  server does; keeps the targets."""

  def __init__(self, **meta):
    super().__init__(dim=10, **meta)
    self.targets = []

  def infer(self, observation, seed=None, **prefix):
    self.sent.append(observation)
    self.kwargs.append({"seed": seed, **prefix})
    r = np.random.default_rng(len(self.sent))
    rel = np.concatenate(
      [0.02 * r.standard_normal((16, 3)), np.tile([1, 0, 0, 0, 1, 0], (16, 1)), r.random((16, 1))],
      1,
    ).astype(np.float32)
    targets = actions_lib.absolute_targets(observation["proprio"][-1], rel, "relative_10d")
    self.targets.append(targets)
    return {"actions": rel, "targets": targets}


def _pose_frame(i):
  """A pose that moves and turns: xyz, the rot6d of a rotation about z by 0.1 i, gripper."""
  c, s = np.cos(0.1 * i), np.sin(0.1 * i)
  pose = np.array([0.3 + 0.01 * i, -0.1, 0.2, c, s, 0, -s, c, 0, 0.5], np.float32)
  return {"image": np.zeros((4, 4, 3), np.uint8), "proprio": pose, "instruction": "go"}
