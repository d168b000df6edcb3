"""`Batches`: a host's normalized batches, made ahead by one background thread, with the
stream's position after each (see position.py).
"""

from __future__ import annotations

import atexit
import queue
import threading
import weakref
from collections.abc import Iterator

from controlvla_jax import types
from controlvla_jax.data import host as host_lib, language, position as position_lib

PREFETCH = 2  # finished batches held ahead of the trainer
# Open batch iterators, closed at exit: workers blocked on the GIL of an exiting interpreter
# would otherwise hang it.
_OPEN: weakref.WeakSet[Batches] = weakref.WeakSet()
atexit.register(lambda: [b.close() for b in list(_OPEN)])


class Batches(Iterator[types.Batch]):
  """NumPy per-host batches, made ahead by one background thread.

  `position()` is where the stream stands after the last batch handed out (None in
  evaluation); `restore(position)` before the first batch continues a saved one. `summaries`
  holds each dataset's bad-data counts, `frames` the frame stage (windows_decoded). Close it (or
  use it as a context manager) when done: its threads run NumPy stages and must stop before the
  interpreter exits (open ones are closed at exit).
  """

  def __init__(
    self, host: host_lib.Host, stats, texts: language.TextEmbeddings, prefetch: int = PREFETCH
  ):
    self.host, self._stats, self._texts, self._prefetch = host, stats, texts, prefetch
    self.summaries, self.frames = host.summaries, host.frames
    self._position = host.start() if host.train else None
    self._queue: queue.Queue = queue.Queue(max(prefetch, 1))
    self._stop, self._thread, self._closed = threading.Event(), None, False
    self._inline = None  # the batch generator itself when prefetch=0
    _OPEN.add(self)

  def position(self) -> dict | None:
    return None if self._position is None else position_lib.copy(self._position)

  def restore(self, position: dict) -> None:
    if self._thread is not None or self._inline is not None:
      raise RuntimeError("restore() must come before the first batch")
    self._position = position_lib.resume(position, self.host.ids, self.host.pi, self.host.pc)

  def close(self) -> None:
    self._closed = True
    self._stop.set()
    if self._inline is not None:
      self._inline.close()
    while self._thread is not None and self._thread.is_alive():
      try:  # unblock the producer, then let it close its stages
        self._queue.get(timeout=0.05)
      except queue.Empty:
        pass
    _OPEN.discard(self)

  def __enter__(self) -> Batches:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def _next_raw(self) -> tuple[dict, dict | None]:
    if not self._prefetch:
      if self._inline is None:
        self._inline = self.host.batches(self._position or self.host.start())
      return next(self._inline)
    if self._thread is None:
      self._thread = threading.Thread(
        target=self._produce, args=(self._position,), daemon=True, name="input-pipeline"
      )
      self._thread.start()
    item = self._queue.get()
    if isinstance(item, BaseException):
      self._closed = True
      raise item
    return item

  def _produce(self, start: dict | None) -> None:
    source = self.host.batches(start or self.host.start())
    try:
      for item in source:
        while not self._stop.is_set():
          try:
            self._queue.put(item, timeout=0.1)
            break
          except queue.Full:
            pass
        if self._stop.is_set():
          return
      self._queue.put(StopIteration())
    except BaseException as e:  # noqa: BLE001 - handed to the consumer, raised there
      self._queue.put(e)
    finally:
      source.close()

  def __next__(self) -> types.Batch:
    if self._closed:
      raise StopIteration
    x, self._position = self._next_raw()
    obs = types.Observation(
      image=x["image"],
      proprio=self._stats.normalize_proprio(x["proprio"]),
      text_embedding=self._texts([str(t) for t in x["instruction"]]),
      object_masks=x.get("masks"),
    )
    return types.Batch(obs, self._stats.normalize_actions(x["actions"]), x["action_is_pad"])
