"""Parallel environments: every query round is one batched policy call, each reply its own."""

import threading

import numpy as np

from controlvla_jax.serving.request import Chunk
from controlvla_jax.sim import parallel


class FakePolicy:
  metadata = {"obs_horizon": 2, "action_horizon": 4}

  def __init__(self):
    self.batches = []

  def prepare(self, observation):
    return {"x": observation["x"]}

  def infer_many(self, prepared, seeds):
    """ServingPolicy.infer_many's replies: one Chunk per request."""
    self.batches.append(len(prepared))
    out = []
    for p, s in zip(prepared, seeds, strict=True):
      actions = np.full((4, 2), p["x"] + s, np.float32)
      out.append(Chunk(actions, actions + 1, infer_ms=0.0, batch=len(prepared)))
    return out


def test_each_round_of_queries_is_one_batched_call():
  policy = FakePolicy()
  lockstep = parallel.LockstepPolicy(policy, threads=3)
  replies = {}

  def env(k, queries):
    client = parallel._Client(lockstep)
    for q in range(queries):
      replies[(k, q)] = client.infer({"x": 10 * k}, seed=q)
    client.close()

  threads = [threading.Thread(target=env, args=(k, 2 + (k == 2))) for k in range(3)]
  for t in threads:
    t.start()
  for t in threads:
    t.join(timeout=30)
  # two rounds of three, then the last thread's third query alone
  assert policy.batches == [3, 3, 1]
  assert lockstep.calls == 3 and lockstep.queries == 7
  for (k, q), reply in replies.items():
    np.testing.assert_array_equal(reply["actions"], np.full((4, 2), 10 * k + q, np.float32))
    np.testing.assert_array_equal(reply["targets"], reply["actions"] + 1)


def test_batch_sizes_cover_every_count():
  assert parallel.batch_sizes(1) == (1,)
  assert parallel.batch_sizes(4) == (1, 2, 4)
  assert parallel.batch_sizes(6) == (1, 2, 4, 6)
