"""Closed-loop evaluation with an injected policy delay: the reply to a request made at control
step t arrives at step t + d, and the simulation does not wait for it.

The server still runs for real (through `evaluate.evaluate`); what is injected is when its reply
becomes visible to the robot-side `AsyncChunkBroker`: `StepDelayExecutor` runs each request at
once (the simulation is paused meanwhile, so inference costs no simulated time) and completes its
future `d` control steps later. Execution modes (controlvla_client/realtime.py):

  sync   the robot stops: COUNT actions per chunk, then it holds its last target d steps
  async  the next request goes out when T_a - COUNT actions remain; a late chunk starts at the
         position of the step it arrives at; nothing conditions it on the running chunk
  rtc    async, with the running chunk sent as the prefix (real-time chunking, soft by default)

All three query every COUNT actions, so at d = 0 sync and async are the same episodes. Per trial
it records the seam jump (mean over chunk switches of |first xyz of the new chunk - the last
executed xyz|, in mm), the mean xyz motion per step, and the steps spent holding.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from typing import Any

import numpy as np

from controlvla_jax.sim import evaluate as evaluate_lib

EXECUTIONS = ("sync", "async", "rtc")


class StepDelayExecutor:
  """Runs a call at once; its future completes after `delay` calls of `tick()` (control steps)."""

  def __init__(self, delay: int):
    if delay < 0:
      raise ValueError(f"delay must be >= 0, got {delay}")
    self.delay, self._waiting = delay, []

  def submit(self, fn, *args, **kwargs) -> concurrent.futures.Future:
    future: concurrent.futures.Future = concurrent.futures.Future()
    try:
      outcome = (True, fn(*args, **kwargs))
    except Exception as e:  # delivered with the reply, as a thread pool would
      outcome = (False, e)
    self._waiting.append([self.delay, future, outcome])
    self._release()
    return future

  def tick(self) -> None:
    for item in self._waiting:
      item[0] -= 1
    self._release()

  def _release(self) -> None:
    for _, future, (ok, value) in [w for w in self._waiting if w[0] <= 0]:
      if ok:
        future.set_result(value)
      else:
        future.set_exception(value)
    self._waiting = [w for w in self._waiting if w[0] > 0]


@dataclasses.dataclass(frozen=True)
class TrialStats:
  seam_jump_mm: float | None  # mean over the trial's chunk switches; None without a switch
  seams: int
  step_mm: float  # mean xyz motion of the targets per step (the scale of a seam jump)
  held_steps: int  # steps without an action of the running chunk (waiting for a reply)


NOISE_BASE = 1_000_000  # evaluation seed s's trials draw noise from seeds NOISE_BASE * s + ...
TRIAL_NOISE_STRIDE = 1000  # noise seeds per trial: query k of trial j uses seed + 1000 j + k


class DelayedBroker:
  """An `AsyncChunkBroker` whose replies arrive `delay_steps` steps late; keeps `TrialStats`.

  It has the synchronous broker's interface (`reset`, `act`), so `evaluate.run_trial` drives it.
  With an int `seed`, the j-th trial (j-th `reset`) draws query k's noise from seed
  `seed + TRIAL_NOISE_STRIDE * j + k`: the same for every mode and delay (paired), and different
  from trial to trial, so that the trials of a cell are independent draws.
  """

  def __init__(
    self,
    client: Any,
    execution: str,
    delay_steps: int,
    *,
    seed: int | None = 0,
    count: int = evaluate_lib.COUNT,
    prefix_mode: str = "soft",
  ):
    from controlvla_client import AsyncChunkBroker

    if execution not in EXECUTIONS:
      raise ValueError(f"execution must be one of {EXECUTIONS}, got {execution!r}")
    horizon = int(client.metadata["action_horizon"])
    self.executor = StepDelayExecutor(delay_steps)
    self.broker = AsyncChunkBroker(
      client,
      execution=execution,
      trigger=horizon - count,
      count=count,
      prefix_mode=prefix_mode,
      seed=seed,
      executor=self.executor,
    )
    self.seed = seed
    self.trials: list[TrialStats] = []
    self._actions: list[np.ndarray] = []
    self._resets = 0

  def reset(self) -> None:
    self.finish()
    if self.seed is not None:
      self.broker.seed = self.seed + TRIAL_NOISE_STRIDE * self._resets
    self._resets += 1
    self.broker.reset()

  @property
  def seam_jumps(self) -> list[np.ndarray]:
    """The running trial's chunk switches (sim/smoothness.py reads when they happen)."""
    return self.broker.seam_jumps

  def act(self, frame: dict) -> np.ndarray:
    action = self.broker.act(frame)
    self.executor.tick()
    self._actions.append(np.asarray(action[:3], np.float64))
    return action

  def finish(self) -> None:
    """Closes the running trial's statistics (`reset` does it for the one before)."""
    if not self._actions:
      return
    jumps = [1e3 * float(np.linalg.norm(j[:3])) for j in self.broker.seam_jumps]
    steps = (
      np.linalg.norm(np.diff(np.stack(self._actions), axis=0), axis=1)
      if len(self._actions) > 1
      else np.zeros(1)
    )
    self.trials.append(
      TrialStats(
        float(np.mean(jumps)) if jumps else None,
        len(jumps),
        1e3 * float(steps.mean()),
        self.broker.held_steps,
      )
    )
    self._actions = []


def evaluate_delayed(
  run_dir: str,
  task: str,
  trials: int,
  *,
  execution: str,
  delay_steps: int,
  seed: int = 0,
  prefix_mode: str = "soft",
  url: str | None = None,
  **kwargs,
) -> tuple[evaluate_lib.EvalResult, list[TrialStats]]:
  """`evaluate.evaluate` with the delay and execution mode injected; query k of trial j uses noise
  seed NOISE_BASE * seed + 1000 j + k. -> (the result, one TrialStats per trial)."""
  made: list[DelayedBroker] = []

  def make(client):
    made.append(
      DelayedBroker(
        client,
        execution,
        delay_steps,
        seed=NOISE_BASE * seed,
        prefix_mode=prefix_mode,
        count=kwargs.get("count", evaluate_lib.COUNT),
      )
    )
    return made[-1]

  result = evaluate_lib.evaluate(
    run_dir, task, trials, seed=seed, make_broker=make, url=url, **kwargs
  )
  made[0].finish()
  return result, made[0].trials


def stats_record(stats: list[TrialStats]) -> dict:
  """Per-trial statistics as JSON-ready lists."""
  return {
    "seam_jump_mm": [s.seam_jump_mm for s in stats],
    "seams": [s.seams for s in stats],
    "step_mm": [s.step_mm for s in stats],
    "held_steps": [s.held_steps for s in stats],
  }


def describe(stats: list[TrialStats]) -> str:
  """One line: the mean seam jump, motion per step and held steps over the trials."""
  jumps = [s.seam_jump_mm for s in stats if s.seam_jump_mm is not None]
  seam = f"{np.mean(jumps):.2f} mm" if jumps else "-"
  return (
    f"seam jump {seam} (motion per step {np.mean([s.step_mm for s in stats]):.2f} mm), "
    f"held {np.mean([s.held_steps for s in stats]):.1f} steps per trial"
  )
