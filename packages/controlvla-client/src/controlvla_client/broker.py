"""Hands a chunk-predicting policy's actions out one control step at a time.

The policy predicts T_a actions per query, the first for the moment of the observation. The
broker executes `count` of them starting at `offset`, then queries again with the latest T_o
frames. `offset` is the number of control steps that pass between taking the observation and
the reply arriving: 0 where the robot waits for the policy (a simulation does), about
latency x control rate on a robot that keeps moving (3 at 10 Hz for ~300 ms, Diffusion Policy's
real-robot setting); skipping actions the robot never waited for throws away the ones meant for
now. With `ensemble_decay` set it instead averages, for each step, every received chunk that
covers it, weighting the i-th oldest prediction by exp(-decay * i) (ACT's temporal ensemble);
`count=1` then queries at every step as ACT does.

What it hands out: the reply's `targets` where the server sends them (absolute poses: each
relative action composed by the server with the pose of the query it was predicted from), else
the raw `actions`. A relative action must never be composed with the pose at execution time:
the robot has moved since the query, and the chunk would drift by that motion.

This broker waits for every reply (`act` blocks while a query runs); `realtime.AsyncChunkBroker`
overlaps the queries with execution instead.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from controlvla_client.history import FrameHistory


class Broker:
  """What both brokers share: `run`, the control loop (`control_loop`) over their `act(frame) ->
  action`, which each defines."""

  act: Callable[[dict], np.ndarray]

  def run(self, get_frame, apply_action, num_steps: int, control_hz: float, **timing) -> int:
    """`control_loop(self.act, get_frame, apply_action, num_steps, control_hz, clock=...,
    sleep=...)`: runs `num_steps` control steps at `control_hz`; returns how many overran their
    period."""
    return control_loop(self.act, get_frame, apply_action, num_steps, control_hz, **timing)


class ActionChunkBroker(Broker):
  """Keeps the observation history and the received chunks of one episode.

  Args:
    client: a connected `PolicyClient` (anything with `.metadata` and `.infer(obs, seed)`).
    offset: index in the chunk of the first executed action: the control steps that pass
      before a reply arrives (the default, 3 with count 5, is the paper's 10 Hz robot; pass 0 where
      the robot waits for the policy).
    count: actions executed per chunk before the next query (offset + count <= T_a).
    ensemble_decay: None executes each chunk as it comes; a float >= 0 ensembles overlapping chunks.
    seed: None lets the server draw noise; an int makes query k use seed + k, so a replayed
      episode gets the same actions.
  """

  def __init__(
    self,
    client: Any,
    offset: int = 3,
    count: int = 5,
    ensemble_decay: float | None = None,
    seed: int | None = None,
  ):
    self._client = client
    self.obs_horizon = int(client.metadata["obs_horizon"])
    self.action_horizon = int(client.metadata["action_horizon"])
    # Frames (and actions) of the training data were `stride` control steps apart.
    self.stride = int(client.metadata.get("frame_stride", 1))
    self._history = FrameHistory(
      self.obs_horizon, self.stride, needs_start=client.metadata.get("proprio") == "relative"
    )
    if offset < 0 or count < 1 or offset + count > self.action_horizon:
      raise ValueError(
        f"need 0 <= offset and 1 <= count with offset + count <= "
        f"{self.action_horizon}; got offset={offset}, count={count}"
      )
    if ensemble_decay is not None and ensemble_decay < 0:
      raise ValueError(f"ensemble_decay must be >= 0, got {ensemble_decay}")
    self.offset, self.count, self.ensemble_decay, self.seed = offset, count, ensemble_decay, seed
    self.reset()

  def reset(self) -> None:
    """Forgets the history and the chunks: call it at the start of every episode."""
    self._history.reset()
    self._chunks: list[tuple[int, np.ndarray]] = []  # (step of the query, actions [T_a, D_a])
    self.step = 0
    self.num_queries = 0

  def observation(self) -> dict[str, Any]:
    """The next request's observation (history.FrameHistory.observation)."""
    return self._history.observation(first=self.num_queries == 0)

  def act(self, frame: dict[str, Any]) -> np.ndarray:
    """Takes this step's frame and returns this step's action.

    Args:
      frame: {"image": uint8 [H, W, 3], "proprio": float32 [D_p], "instruction": str, and
        "object_masks": uint8 [N, H, W] (or "object_prompt": N names) when the policy has an
        object branch}.

    Returns:
      float32 [D_a], unnormalized.
    """
    self._history.append(frame)
    if self.step % (self.count * self.stride) == 0:
      seed = None if self.seed is None else self.seed + self.num_queries
      reply = self._client.infer(self.observation(), seed=seed)
      actions = np.asarray(reply["targets"] if "targets" in reply else reply["actions"], np.float32)
      self._chunks.append((self.step, actions))
      self.num_queries += 1
    action = self._action_at(self.step)
    self.step += 1
    # Keep only the chunks that still cover a future step.
    self._chunks = [
      (s, a) for s, a in self._chunks if self.offset + (self.step - s) / self.stride <= len(a) - 1
    ]
    return action

  def reads_frame(self, step: int | None = None) -> bool:
    """Whether the frame `act` takes at episode step `step` (default: the next call's) will be
    part of a request; a caller whose frames are expensive (a renderer) may send, for the others,
    a frame with only its proprio. A query at step q reads the frames q, q - stride, ...,
    (T_o - 1) * stride back, clamped to the episode's first, so with T_o = 2 and a query every
    8 steps two frames in eight are read."""
    t = self.step if step is None else int(step)
    period = self.count * self.stride
    return t == 0 or any((t + self.stride * k) % period == 0 for k in range(self.obs_horizon))

  def _action_at(self, t: int) -> np.ndarray:
    if self.ensemble_decay is None:
      s, actions = self._chunks[-1]
      return self._lookup(actions, t - s)
    preds = np.stack([self._lookup(a, t - s) for s, a in self._chunks])  # oldest first
    w = np.exp(-self.ensemble_decay * np.arange(len(preds)))
    return (np.tensordot(w, preds, 1) / w.sum()).astype(np.float32)

  def _lookup(self, actions: np.ndarray, dt: int) -> np.ndarray:
    return chunk_at(actions, self.offset + dt / self.stride)


def chunk_at(actions: np.ndarray, u: float) -> np.ndarray:
  """The chunk's action at (fractional) position u, clamped to its last: between two of its
  actions (stride > 1) linearly interpolated, as targets that far apart are on a robot."""
  i = min(int(u), len(actions) - 1)
  j, frac = min(i + 1, len(actions) - 1), u - int(u)
  return (
    actions[i] if frac == 0 else ((1 - frac) * actions[i] + frac * actions[j]).astype(np.float32)
  )


def control_loop(
  act: Callable[[dict], np.ndarray],
  get_frame: Callable[[], dict],
  apply_action: Callable[[np.ndarray], None],
  num_steps: int,
  control_hz: float,
  clock: Callable[[], float] = time.monotonic,
  sleep: Callable[[float], None] = time.sleep,
) -> int:
  """Runs `num_steps` control steps at `control_hz`; returns how many overran their period.

  A step that overruns (a query slower than the period, say) starts the next one at once and
  shifts the schedule rather than rushing to catch up.
  """
  period, overruns = 1.0 / control_hz, 0
  deadline = clock()
  for _ in range(num_steps):
    apply_action(act(get_frame()))
    deadline += period
    delay = deadline - clock()
    if delay > 0:
      sleep(delay)
    else:
      overruns += 1
      deadline = clock()
  return overruns
