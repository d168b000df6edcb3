"""Lost peers: in a run of several processes, one that dies or hangs ends the others within
`train.peer_timeout_s`, each with one line naming it and status 1, instead of a C++ abort.

JAX's coordination service notices a silent process too (its heartbeat), but it ends the others
with a fatal log line and a stack trace. Here a thread of each process meets the others at one
of the service's barriers (orbax's public handle on it, as trainer.barrier) every timeout / 4
seconds during the training loop. A barrier that times out names the processes that did not come
("Some timed out task names: 1"); the thread writes the line and ends its process with os._exit
(the main thread may be waiting in a collective that never returns, and a clean exit would wait
at JAX's shutdown barrier for the lost peer). `heartbeat_s` sets JAX's own heartbeat longer, so
this comes first. An exception from a collective in the main thread (gloo gives up on a lost peer
after 30 s) waits for the watch's verdict before it is raised, so it is not a traceback either.

Not covered: process 0 hosts the coordination service, and when it dies JAX's error polling
aborts every other process at once ("the leader task was preempted/died"), before any barrier.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
from collections.abc import Callable

import jax

LOST_STATUS = 1


def heartbeat_s(peer_timeout_s: float) -> int:
  """The heartbeat timeout for jax.distributed.initialize: well beyond the watch's, so a lost
  peer is reported by the watch (one line) before JAX's abort. (On a loaded 2-core machine
  JAX declared a peer SIGKILLed 6 s before lost at 30 s, its last heartbeat taken long before:
  hence 5 x, and at least JAX's default 100 s.)"""
  return int(max(100, 5 * peer_timeout_s))


def lost_tasks(error: str) -> list[int]:
  """The processes a barrier's error names: those that did not come before it timed out ("Some
  timed out task names:\\n1\\n3"), or one the service found silent first ("Task 1 heartbeat
  timeout")."""
  m = re.search(r"timed out task names:(.*?)(?:\n\s*\n|$)", error, re.S)
  if m:
    return [int(t) for t in re.findall(r"(?:task:)?(\d+)", m.group(1))]
  return [int(t) for t in re.findall(r"Task (\d+) heartbeat timeout", error)]


def describe(error: BaseException, timeout_s: float) -> str:
  """The one line for a lost peer, from the error of the barrier that did not complete."""
  text, n = str(error), jax.process_count()
  lost = lost_tasks(text)
  if lost:
    who = ", ".join(f"process {t}" for t in lost) + f" of {n}"
    why = (
      f"did not answer within {timeout_s:g} s"
      if "timed out task names" in text
      else "stopped sending heartbeats"
    ) + " (killed, crashed or hung)"
  else:
    who, why = "a peer process", f"is unreachable ({text.splitlines()[0][:200]})"
  return (
    f"lost peer: {who} {why}; process {jax.process_index()} stops too. Restart every process "
    "with the same command to resume from the newest checkpoint they all completed"
  )


class Watch:
  """While started, ends this process with one line when a peer stops answering.

  Args:
    timeout_s: how long a barrier waits for every process (train.peer_timeout_s).
    barrier: (key, timeout_ms) -> None, raising when not every process came (default: the
      coordination service's, through orbax).
    exit: ends the process (os._exit; a test passes its own).
  """

  def __init__(
    self,
    timeout_s: float,
    barrier: Callable[..., None] | None = None,
    exit: Callable[[int], None] = os._exit,
  ):
    self.timeout_s, self._barrier, self._exit = timeout_s, barrier, exit
    self._stop = threading.Event()
    self._thread: threading.Thread | None = None
    self.verdict: str | None = None  # the line, once a peer is lost

  def start(self, tag: str) -> None:
    """Starts watching (call it where every process is at once: after a barrier); `tag` is
    the same on every process and new to the run (the barriers' keys)."""
    if self._thread is not None or (self._barrier is None and jax.process_count() == 1):
      return
    if self._barrier is None:
      import orbax.checkpoint as ocp

      self._barrier = ocp.multihost.get_barrier_sync_fn()
    self._thread = threading.Thread(
      target=self._run, args=(tag,), name="controlvla-peers", daemon=True
    )
    self._thread.start()

  def _run(self, tag: str) -> None:
    n = 0
    while not self._stop.is_set():
      try:
        self._barrier(key=f"controlvla-peers-{tag}-{n}", timeout_ms=int(self.timeout_s * 1000))
      except Exception as e:
        if self._stop.is_set():  # the peers left the loop first: a normal end
          return
        self.verdict = describe(e, self.timeout_s)
        sys.stdout.flush()
        os.write(2, (self.verdict + "\n").encode())
        self._exit(LOST_STATUS)
        return
      n += 1
      self._stop.wait(self.timeout_s / 4)

  def settle(self, error: BaseException) -> None:
    """Called with an exception from the loop: one from the runtime (a collective that lost its
    peer) waits until the watch has had time to give its verdict (which ends the process)."""
    if self._thread is None or not isinstance(error, jax.errors.JaxRuntimeError):
      return
    end = time.monotonic() + 1.5 * self.timeout_s
    while self._thread.is_alive() and self.verdict is None and time.monotonic() < end:
      time.sleep(0.1)

  def stop(self) -> None:
    """Stops watching; a barrier in flight ends on its own (a daemon thread)."""
    self._stop.set()
