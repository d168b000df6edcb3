"""The policy thread: serves queued requests, several at a time, in arrival order.

Connections submit jobs from the event loop; one thread takes the oldest job and, without
waiting for more, every job already queued behind it (up to `max_batch`), and hands them to
`serve` at once. Batching costs a lone request nothing: it is served the moment the thread is
free, and requests that arrive while a batch runs are the next batch. A job whose future was
cancelled (its request timed out) is dropped before it is served.
"""

from __future__ import annotations

import concurrent.futures
import queue
import threading
from collections.abc import Callable, Sequence
from typing import Any

Serve = Callable[[Sequence[Any]], Sequence[Any]]  # jobs -> one result (or exception) per job


class Batcher:
  """One worker thread calling `serve(jobs)` on the jobs queued together.

  Args:
    serve: takes a list of jobs and returns one result per job, in order; a returned
      BaseException instance fails that job alone, a raised one fails the whole batch.
    max_batch: the most jobs handed to one `serve` call.
    name: the worker thread's name.
  """

  def __init__(self, serve: Serve, max_batch: int = 1, name: str = "policy"):
    if max_batch < 1:
      raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    self._serve, self.max_batch = serve, max_batch
    self._queue: queue.SimpleQueue = queue.SimpleQueue()
    self._submitted = threading.Condition()
    self._thread = threading.Thread(target=self._run, name=name, daemon=True)
    self._thread.start()

  def submit(self, job: Any) -> concurrent.futures.Future:
    """Queues `job`; the future gets its result. Cancel it to drop a job not yet served."""
    future: concurrent.futures.Future = concurrent.futures.Future()
    with self._submitted:
      self._queue.put((job, future))
      self._submitted.notify_all()
    return future

  @property
  def queued(self) -> int:
    """Jobs waiting for the thread (not counting the batch it is serving)."""
    return self._queue.qsize()

  def wait_queued(self, n: int, timeout: float | None = None) -> bool:
    """Blocks until at least `n` jobs wait; False if `timeout` seconds passed first."""
    with self._submitted:
      return self._submitted.wait_for(lambda: self.queued >= n, timeout)

  def close(self) -> None:
    """Serves what is queued, then stops the thread."""
    self._queue.put(None)
    self._thread.join()

  def _take(self) -> list[tuple[Any, concurrent.futures.Future]] | None:
    """The oldest live job and those queued behind it; None once closed."""
    batch, closed = [], False
    first = self._queue.get()
    pending = [first]
    while len(pending) < self.max_batch and not self._queue.empty():
      pending.append(self._queue.get_nowait())
    for item in pending:
      if item is None:
        closed = True
      elif item[1].set_running_or_notify_cancel():
        batch.append(item)
    if closed:
      self._queue.put(None)  # stop after this batch
    return None if closed and not batch else batch

  def _run(self) -> None:
    while (batch := self._take()) is not None:
      if not batch:
        continue
      try:
        results = self._serve([job for job, _ in batch])
      except BaseException as e:  # the batch failed as a whole
        results = [e] * len(batch)
      for (_, future), result in zip(batch, results, strict=True):
        if isinstance(result, BaseException):
          future.set_exception(result)
        else:
          future.set_result(result)
