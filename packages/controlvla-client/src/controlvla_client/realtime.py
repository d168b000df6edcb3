"""A chunk broker that never makes the control loop wait for the policy.

While a chunk executes, the next request goes out in the background once `trigger` of its
actions remain; `act` only looks whether the reply is in. A reply's actions[k] belongs to k
frame strides after its query, so a chunk that arrives d steps after its query starts at its
position d/stride: the actions whose time has passed are dropped (as Diffusion Policy's
real-robot loop does). Between chunks, and before an episode's first one, the robot holds its
last target (or, at an episode's start, its current pose).

Execution modes:
  "async"  as above; consecutive chunks are independent samples, so the seam between them jumps.
  "rtc"    real-time chunking: each request carries the running chunk's actions for the times of
           the new chunk's first positions as `action_prefix` (in the reply's units: relative to
           the new query pose), `prefix_frozen` = the expected delay (the largest of the recent
           delays, in chunk positions), and the server continues them (`prefix_mode`, "soft" by
           default; "hard" sends only the frozen actions and keeps them exactly).
  "sync"   the robot stops: `count` actions of each chunk, then it holds its last target until
           the next chunk arrives, which then starts at its first action. With replies that
           arrive at once this is `ActionChunkBroker(offset=0, count=count)`.

The request runs on `executor` (a one-thread pool by default; a simulation passes one whose
futures complete a given number of control steps later). The connection is used by that thread
alone, one request at a time.
"""

from __future__ import annotations

import collections
import concurrent.futures
import math
from typing import Any

import numpy as np

from controlvla_client import poses
from controlvla_client.broker import Broker, chunk_at
from controlvla_client.history import FrameHistory

EXECUTIONS = ("async", "rtc", "sync")


class AsyncChunkBroker(Broker):
  """Keeps the history, the running chunk and at most one request in flight.

  Args:
    client: a connected `PolicyClient` (anything with `.metadata` and `.infer`).
    execution: "async", "rtc" or "sync" (module docstring).
    trigger: async/rtc: request the next chunk when this many actions of the running one remain
      (1 <= trigger < T_a); a reply later than trigger - 1 steps leaves the robot holding.
    count: sync: actions executed per chunk.
    prefix_mode: rtc: "soft" (guidance over the whole overlap) or "hard".
    seed: None lets the server draw noise; an int makes query k of an episode use seed + k.
    executor: runs the requests (`submit(fn, *args, **kwargs)` -> Future).
    delay_window: how many recent delays the rtc delay estimate looks at.
  """

  def __init__(
    self,
    client: Any,
    execution: str = "async",
    trigger: int = 8,
    count: int = 8,
    prefix_mode: str = "soft",
    seed: int | None = None,
    executor: Any = None,
    delay_window: int = 5,
  ):
    meta = client.metadata
    self._client, self.execution, self.prefix_mode, self.seed = client, execution, prefix_mode, seed
    self.horizon, self.stride = int(meta["action_horizon"]), int(meta.get("frame_stride", 1))
    self.action_space = meta.get("action_space", "relative_10d")
    if execution not in EXECUTIONS or prefix_mode not in ("soft", "hard"):
      raise ValueError(
        f"execution must be one of {EXECUTIONS} and prefix_mode soft or hard; "
        f"got {execution!r}, {prefix_mode!r}"
      )
    if not 1 <= trigger < self.horizon or not 1 <= count <= self.horizon:
      raise ValueError(
        f"need 1 <= trigger < {self.horizon} and 1 <= count <= {self.horizon}; "
        f"got trigger={trigger}, count={count}"
      )
    self.trigger, self.count = trigger, count
    self._own_executor = executor is None
    self._executor = executor or concurrent.futures.ThreadPoolExecutor(1, "policy-request")
    self._history = FrameHistory(
      int(meta["obs_horizon"]), self.stride, needs_start=meta.get("proprio") == "relative"
    )
    self.delays: collections.deque[int] = collections.deque(maxlen=delay_window)
    self._pending: tuple[concurrent.futures.Future, int, bool] | None = None
    self.reset()

  def reset(self) -> None:
    """Starts an episode. A request still in flight is left to finish, and its reply dropped."""
    self._history.reset()
    if self._pending is not None:
      self._pending = (self._pending[0], self._pending[1], True)  # stale
    self._chunk: np.ndarray | None = None  # float32 [T_a, D_a], targets
    self._origin = 0  # the step that the chunk's first action belongs to
    self._last: np.ndarray | None = None  # the last action handed out
    self.step = self.num_queries = 0
    # Per chunk after the episode's first: its first action minus the action before it.
    self.seam_jumps: list[np.ndarray] = []
    self.held_steps = 0  # steps without an action of the running chunk (waiting)

  def act(self, frame: dict[str, Any]) -> np.ndarray:
    """Takes this step's frame and returns this step's action at once (never waits for a reply).

    Args:
      frame: as `ActionChunkBroker.act` takes it.

    Returns:
      float32 [D_a], an absolute target (the reply's `targets`).

    Raises:
      whatever the request raised (ServerError, TimeoutError, ...), at the step its reply was due.
    """
    self._history.append(frame)
    had_chunk = self._chunk is not None
    switched = self._poll()
    if self._pending is None and self._wants_request():
      self._send()
      switched = self._poll() or switched  # a reply that is in at once (no delay)
    action = self._action()
    if switched and had_chunk:
      self.seam_jumps.append(action - self._last)
    self._last, self.step = action, self.step + 1
    return action

  def _position(self) -> float:
    return (self.step - self._origin) / self.stride

  def _wants_request(self) -> bool:
    if self._chunk is None:
      return True
    if self.execution == "sync":
      return self.step - self._origin >= self.count * self.stride
    return self._position() >= self.horizon - self.trigger

  def _action(self) -> np.ndarray:
    u = self._position()
    done = u >= self.count if self.execution == "sync" else u > self.horizon - 1
    if self._chunk is None or done:
      self.held_steps += 1
      if self._last is not None:
        return self._last
      return np.asarray(self._history.latest["proprio"], np.float32).copy()
    return chunk_at(self._chunk, u)

  def _send(self) -> None:
    obs = self._history.observation(first=self.num_queries == 0)
    kwargs: dict[str, Any] = {"seed": None if self.seed is None else self.seed + self.num_queries}
    if self.execution == "rtc" and self._chunk is not None:
      kwargs.update(self._prefix(obs["proprio"][-1]))
    future = self._executor.submit(self._client.infer, obs, **kwargs)
    self._pending = (future, self.step, False)
    self.num_queries += 1

  def _prefix(self, query_pose: np.ndarray) -> dict[str, Any]:
    """The running chunk's actions for the new chunk's positions 0, 1, ... while it has them."""
    u0 = self._position()
    length = min(self.horizon - 1, math.floor(self.horizon - 1 - u0) + 1)
    if length < 1:
      return {}
    targets = np.stack([chunk_at(self._chunk, u0 + j) for j in range(length)])
    prefix = poses.relative_to(query_pose, targets, self.action_space)
    frozen = min(length, math.ceil(max(self.delays, default=0) / self.stride))
    if self.prefix_mode == "hard":
      return {} if frozen == 0 else {"action_prefix": prefix[:frozen], "prefix_mode": "hard"}
    return {"action_prefix": prefix, "prefix_mode": "soft", "prefix_frozen": frozen}

  def _poll(self) -> bool:
    """Takes a reply in if one has arrived; True when it became the running chunk."""
    if self._pending is None or not self._pending[0].done():
      return False
    future, sent, stale = self._pending
    self._pending = None
    if stale:  # the previous episode's: whatever it holds (an error too) is dropped
      return False
    reply = future.result()  # done: does not wait
    self.delays.append(self.step - sent)
    self._chunk = np.asarray(
      reply["targets"] if "targets" in reply else reply["actions"], np.float32
    )
    self._origin = self.step if self.execution == "sync" else sent
    return True

  def close(self) -> None:
    """Stops the request thread (after the request in flight, if any)."""
    if self._own_executor:
      self._executor.shutdown(wait=True)

  def __enter__(self) -> AsyncChunkBroker:
    return self

  def __exit__(self, *exc) -> None:
    self.close()
