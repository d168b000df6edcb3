"""Closed-loop evaluation in E parallel environments of one process, one batched policy call.

Each environment runs its share of the trials in its own thread (MuJoCo steps and renders
outside the GIL), with the ordinary broker (`ActionChunkBroker`), whose client is a
`LockstepPolicy` slot: a query waits until every environment still running trials has queried,
then all of them are answered by one `ServingPolicy.infer_many` call (a batch of E observations
costs little more than one at these sizes). No server, sockets or serialization; trial i has the
layout and the noise seeds it has in a sequential evaluation (`evaluate.run_trials`), and its
rollout differs only by the float noise of a batched call.
"""

from __future__ import annotations

import secrets
import threading
from collections.abc import Callable


class LockstepPolicy:
  """Gathers one query from each of `threads` environment threads into one batched call."""

  def __init__(self, policy, threads: int):
    self.policy, self.metadata = policy, policy.metadata
    self._cond = threading.Condition()
    self._active, self._pending = threads, []
    self.calls, self.queries = 0, 0

  def infer(self, observation: dict, seed: int | None = None) -> dict:
    """A client's `infer`: blocks until this query's batch has been served."""
    prepared = self.policy.prepare(observation)
    seed = secrets.randbelow(2**32) if seed is None else int(seed)
    slot: dict = {}
    with self._cond:
      self._pending.append((prepared, seed, slot))
      self._serve_if_all_waiting()
      while not slot:
        self._cond.wait()
    if "error" in slot:
      raise slot["error"]
    return slot["reply"]

  def leave(self) -> None:
    """A thread that has run all its trials: the others no longer wait for it."""
    with self._cond:
      self._active -= 1
      self._serve_if_all_waiting()

  def _serve_if_all_waiting(self) -> None:
    if not self._pending or len(self._pending) < self._active:
      return
    jobs, self._pending = self._pending, []
    try:
      served = self.policy.infer_many([p for p, _, _ in jobs], [s for _, s, _ in jobs])
      for (_, _, slot), chunk in zip(jobs, served, strict=True):  # the server's reply fields
        slot["reply"] = {"actions": chunk.actions, "targets": chunk.targets}
    except Exception as e:  # noqa: BLE001 - every waiting thread raises it
      for _, _, slot in jobs:
        slot["error"] = e
    self.calls += 1
    self.queries += len(jobs)
    self._cond.notify_all()


class _Client:
  """What a broker needs of a client (`metadata`, `infer`); `close` leaves the lockstep."""

  def __init__(self, lockstep: LockstepPolicy):
    self.lockstep, self.metadata = lockstep, lockstep.metadata

  def infer(self, observation: dict, seed: int | None = None) -> dict:
    return self.lockstep.infer(observation, seed)

  def close(self) -> None:
    self.lockstep.leave()


def batch_sizes(envs: int) -> tuple[int, ...]:
  """Compiled batch sizes for up to `envs` queries at once: powers of two, and `envs`."""
  return tuple(sorted({1, envs} | {2**k for k in range(envs.bit_length()) if 2**k <= envs}))


def run(
  spec: dict, trials: int, envs: int, policy, record: Callable, run_trials: Callable
) -> LockstepPolicy:
  """Trials 0..trials-1 of `spec` (evaluate's), dealt round-robin to `envs` environment threads
  served by `policy` (a warmed-up ServingPolicy compiled for `batch_sizes(envs)`);
  `record(i, TrialResult)` after each. `run_trials(spec, indices, broker, record)` rolls a
  thread's trials out (evaluate.run_trials_with: passed in, so this module needs no import of
  the evaluation's). Returns the lockstep (its call and query counts)."""
  envs = max(1, min(envs, trials))
  lockstep, lock, errors = LockstepPolicy(policy, envs), threading.Lock(), []

  def locked(i, result):
    with lock:
      record(i, result)

  def work(k: int) -> None:
    client = _Client(lockstep)
    try:
      run_trials(spec, list(range(k, trials, envs)), client, locked)
    except BaseException as e:  # noqa: BLE001 - raised in the caller's thread
      errors.append(e)
      client.close()

  threads = [threading.Thread(target=work, args=(k,), daemon=True) for k in range(envs)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  if errors:
    raise errors[0]
  return lockstep
