"""The lost-peer watch (training/peers.py) with a barrier of the test's own: a barrier that times
out ends the process with one line naming who did not come; a stopped watch ends nothing."""

import threading

import jax
import pytest

from controlvla_jax.training import peers

# What the coordination service raises when process 1 never reaches a barrier (JAX 0.10).
TIMED_OUT = (
  "DEADLINE_EXCEEDED: Barrier timed out. Id: b1::0. This usually happens because a task "
  "triggered the barrier too early or too slowly. Please look at the task logs (both timed out "
  "and first task) to debug further.\n# of tasks that reached the barrier: 1/2.\nThe first task "
  "at the barrier: 0. Some timed out task names:\n1\n\n\nRPC: /xla.coordination."
  "CoordinationService/Barrier [type.googleapis.com/tensorflow.CoordinationServiceError='']"
)


def test_a_timed_out_barrier_names_the_processes_that_did_not_come():
  assert peers.lost_tasks(TIMED_OUT) == [1]
  assert peers.lost_tasks(TIMED_OUT.replace(":\n1\n", ":\n/job:jax_worker/task:3\n2\n")) == [3, 2]
  assert peers.lost_tasks("UNAVAILABLE: Failed to send RPC to coordination service") == []
  silent = "INTERNAL: Barrier failed because: task is set to ERROR: UNAVAILABLE: Task 1 heartbeat"
  assert peers.lost_tasks(silent + " timeout. This indicates that the remote task has failed") == [
    1
  ]
  line = peers.describe(RuntimeError(TIMED_OUT), 10)
  assert line.startswith("lost peer: process 1 of ") and "within 10 s" in line
  assert "\n" not in line and "Restart every process" in line
  other = peers.describe(RuntimeError("UNAVAILABLE: connection reset\nmore"), 10)
  assert "a peer process is unreachable (UNAVAILABLE: connection reset)" in other


class Barrier:
  """Passes `passes` times, then raises the timeout error (or blocks until released)."""

  def __init__(self, passes: int):
    self.passes, self.keys, self.release = passes, [], threading.Event()

  def __call__(self, key, timeout_ms):
    self.keys.append((key, timeout_ms))
    if len(self.keys) > self.passes:
      self.release.wait(5)
      raise jax.errors.JaxRuntimeError(TIMED_OUT)


def test_a_lost_peer_ends_the_process_with_one_line(capfd):
  barrier, exited = Barrier(passes=2), []
  watch = peers.Watch(0.2, barrier=barrier, exit=exited.append)
  watch.start("7")
  barrier.release.set()
  watch._thread.join(5)
  assert exited == [peers.LOST_STATUS]
  assert [k for k, _ in barrier.keys] == [f"controlvla-peers-7-{n}" for n in range(3)]
  assert {t for _, t in barrier.keys} == {200}
  err = capfd.readouterr().err.splitlines()
  assert err == [watch.verdict] and err[0].startswith("lost peer: process 1 of ")


def test_a_stopped_watch_ends_nothing():
  """The peers leave the loop at about the same time: a barrier that fails after stop() is
  their normal end."""
  barrier, exited = Barrier(passes=1), []
  watch = peers.Watch(0.2, barrier=barrier, exit=exited.append)
  watch.start("0")
  while len(barrier.keys) < 2:
    pass
  watch.stop()
  barrier.release.set()
  watch._thread.join(5)
  assert exited == [] and watch.verdict is None


@pytest.mark.parametrize("runtime", [True, False])
def test_an_error_from_a_collective_waits_for_the_verdict(runtime):
  """A runtime error (a collective whose peer is gone) waits for the watch, whose barrier fails
  0.2 s later; any other error returns at once, the barrier still pending."""
  barrier, exited = Barrier(passes=0), []
  watch = peers.Watch(0.5, barrier=barrier, exit=exited.append)
  watch.start("0")
  if runtime:
    threading.Timer(0.2, barrier.release.set).start()
  watch.settle(jax.errors.JaxRuntimeError("gloo: peer closed") if runtime else ValueError())
  assert (watch.verdict is not None) == runtime
  barrier.release.set()
  watch._thread.join(5)
  assert exited == [peers.LOST_STATUS]


def test_one_process_starts_no_thread():
  watch = peers.Watch(1.0)
  watch.start("0")
  assert watch._thread is None
  watch.settle(jax.errors.JaxRuntimeError("x"))  # returns at once
  watch.stop()
  assert peers.heartbeat_s(10) == 100 and peers.heartbeat_s(60) == 300
