"""A bounded parallel map over an endless iterator, in order (or in completion order).

Frame decoding runs in worker threads (OpenCV and NumPy release the GIL). In order (the
default, `data.deterministic`), the results come out as the items went in, so a batch holds the
same windows whatever the thread schedule; out of order, a slow window does not hold up the ones
behind it. At most `depth` items are in flight.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
from collections.abc import Callable, Iterable, Iterator


def parallel_map(
  fn: Callable, items: Iterable, *, workers: int, depth: int, ordered: bool = True
) -> Iterator[tuple]:
  """(item, fn(item)) for every item; an exception in `fn` is raised here."""
  items = iter(items)
  with cf.ThreadPoolExecutor(max(workers, 1), thread_name_prefix="frames") as pool:
    pending: collections.deque = collections.deque()
    try:
      for item in items:
        pending.append((item, pool.submit(fn, item)))
        while len(pending) >= depth:
          yield _take(pending, ordered)
      while pending:
        yield _take(pending, ordered)
    finally:
      for _, future in pending:
        future.cancel()


def _take(pending: collections.deque, ordered: bool) -> tuple:
  if ordered:
    item, future = pending.popleft()
    return item, future.result()
  cf.wait([f for _, f in pending], return_when=cf.FIRST_COMPLETED)
  for i, (item, future) in enumerate(pending):
    if future.done():
      del pending[i]
      return item, future.result()
  raise AssertionError("a finished future vanished")  # unreachable: wait() returned one
