"""Batching across connections: the policy thread serves what is queued together in one call."""

import threading

import numpy as np
import pytest

from controlvla_client import PolicyClient
from controlvla_jax.serving.batching import Batcher


class Gate:
  """A `serve` for a Batcher that records each call's jobs; the job "hold" waits for `release`."""

  def __init__(self):
    self.calls, self.entered, self.release = [], threading.Event(), threading.Event()

  def __call__(self, jobs):
    self.calls.append(list(jobs))
    if "hold" in jobs:
      self.entered.set()
      assert self.release.wait(timeout=600), "the test never released the batch"
    return [ValueError(j) if j == "bad" else j.upper() for j in jobs]


def test_jobs_queued_while_a_batch_runs_are_served_together_in_order():
  gate = Gate()
  batcher = Batcher(gate, max_batch=3)
  first = batcher.submit("hold")
  assert gate.entered.wait(timeout=600)
  later = [batcher.submit(j) for j in ("a", "b", "bad", "c")]
  assert batcher.wait_queued(4, timeout=600)
  gate.release.set()
  assert first.result(timeout=600) == "HOLD"
  assert [f.result(timeout=600) for f in later[:2]] + [later[3].result(timeout=600)] == [
    "A",
    "B",
    "C",
  ]
  with pytest.raises(ValueError):
    later[2].result(timeout=600)  # one job's error fails that job alone
  batcher.close()
  assert gate.calls == [["hold"], ["a", "b", "bad"], ["c"]]  # at most max_batch per call


def test_a_cancelled_job_is_dropped_before_it_is_served():
  gate = Gate()
  batcher = Batcher(gate, max_batch=4)
  batcher.submit("hold")
  assert gate.entered.wait(timeout=600)
  dropped, kept = batcher.submit("x"), batcher.submit("y")
  assert dropped.cancel()  # e.g. its request timed out while queued
  gate.release.set()
  assert kept.result(timeout=600) == "Y"
  batcher.close()
  assert gate.calls == [["hold"], ["y"]]


def test_a_batched_call_equals_the_single_calls(policy, batched_policy, make_obs):
  prepared = [batched_policy.prepare(make_obs(seed=i)) for i in range(3)]
  seeds = [11, 12, 13]
  served = batched_policy.infer_many(prepared, seeds)  # padded to the batch size 4
  assert [chunk.batch for chunk in served] == [3, 3, 3]
  for p, seed, chunk in zip(prepared, seeds, served, strict=True):
    alone, _ = policy.infer(p, seed)  # the same weights at batch size 1
    # Same noise per seed; XLA's kernels block differently per batch size, so not bit for bit.
    np.testing.assert_allclose(chunk.actions, alone, atol=1e-5, rtol=0)
  assert not np.allclose(served[0].actions, served[1].actions)


def test_concurrent_clients_are_batched_and_get_their_own_answers(
  batched_policy, start_server, make_obs
):
  gated = GatedPolicy(batched_policy)
  server = start_server(gated)
  expected = [
    batched_policy.infer(batched_policy.prepare(make_obs(seed=i)), i)[0] for i in range(4)
  ]
  replies = [None] * 4

  def ask(i):
    with PolicyClient(server.url) as client:
      replies[i] = client.infer(make_obs(seed=i), seed=i)

  first = threading.Thread(target=ask, args=(0,))
  first.start()
  assert gated.entered.wait(timeout=600)  # request 0 holds the policy thread
  others = [threading.Thread(target=ask, args=(i,)) for i in (1, 2, 3)]
  for t in others:
    t.start()
  assert server.server.batcher.wait_queued(3, timeout=600)
  gated.release.set()
  for t in [first, *others]:
    t.join()
  assert [r["timing"]["batch"] for r in replies] == [1, 3, 3, 3]
  for reply, want in zip(replies, expected, strict=True):
    np.testing.assert_allclose(reply["actions"], want, atol=1e-5, rtol=0)


class GatedPolicy:
  """A policy whose first batch waits until `release` is set (`entered` once it waits)."""

  def __init__(self, inner):
    self.metadata, self.request, self.model_input = inner.metadata, inner.request, inner.model_input
    self.batch_sizes, self._inner = inner.batch_sizes, inner
    self.entered, self.release = threading.Event(), threading.Event()

  def infer_many(self, inputs, seeds):
    if not self.entered.is_set():
      self.entered.set()
      assert self.release.wait(timeout=600), "the test never released the policy"
    return self._inner.infer_many(inputs, seeds)
