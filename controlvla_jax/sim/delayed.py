"""Closed-loop evaluation with a policy delay: the reply to a request made at control step t
arrives at step t + d, and the simulation does not wait for it.

The server runs for real (through `evaluate.evaluate`); what is chosen is when its reply becomes
visible to the robot-side `AsyncChunkBroker`:

  injected      `StepDelayExecutor` runs each request at once (the simulation is paused
                meanwhile, so inference costs no simulated time) and completes its future `d`
                control steps later.
  real latency  `RealLatencyExecutor` runs each request on a thread while the simulation steps at
                a fixed rate of `rate_hz` control steps per second of wall time; a reply is seen
                at the first step that begins after it arrived, so d is whatever the server took
                (measured per reply, `TrialStats.delay_steps_measured`).

Execution modes (controlvla_client/realtime.py):

  sync   the robot stops: COUNT actions per chunk, then it holds its last target d steps
  async  the next request goes out when T_a - COUNT actions remain; a late chunk starts at the
         position of the step it arrives at; nothing conditions it on the running chunk
  rtc    async, with the running chunk sent as the prefix (real-time chunking, soft by default)

All three query every COUNT actions, so at d = 0 sync and async are the same episodes. Per trial
it records the seam jump (mean over chunk switches of |first xyz of the new chunk - the last
executed xyz|, in mm), the mean xyz motion per step, and the steps spent holding; with real
latency also each reply's delay in steps and wall latency, and the steps that began late.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import time
from collections.abc import Callable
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

  def start(self) -> None:
    """A trial begins (nothing to do: the delay is counted in steps, not on a clock)."""

  def begin_step(self) -> None:
    """A control step begins (nothing to do, see `start`)."""

  def measured(self) -> dict:
    """Nothing is measured: the delay is the injected one."""
    return {}


@dataclasses.dataclass
class _Request:
  future: concurrent.futures.Future  # the broker's: done once the reply is visible
  running: concurrent.futures.Future  # the thread's: done when the reply has arrived
  step: int  # the control step it was sent at
  sent: float  # clock time it was sent at


class RealLatencyExecutor:
  """Runs each call on a real thread while the control loop keeps `rate_hz` steps per second.

  The caller marks each control step's beginning with `begin_step()`: it sleeps until the step's
  start on a fixed grid of 1/rate_hz seconds, then makes visible (completes the futures of) the
  replies that have arrived, so a reply is seen at the first step that begins after it arrived,
  never at the step it was sent at. A step that begins late (the work since the previous one took
  longer than the period: the environment step, rendering, the broker) is an overrun: it starts
  at once, the grid restarts from it, and it is counted with its lateness in `measured()`, since
  the simulated clock then ran slower than `rate_hz`. `start()` begins a trial: it waits for a
  request still in flight (its reply, stale, is handed over unmeasured) and restarts the clock.

  Args:
    rate_hz: control steps per second of wall time.
    clock, sleep: the wall clock (seconds) and a sleep of it, replaceable in tests.
  """

  def __init__(
    self,
    rate_hz: float,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
  ):
    if not rate_hz > 0:
      raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    self.rate_hz, self.period = float(rate_hz), 1.0 / rate_hz
    self._clock, self._sleep = clock, sleep
    self._pool = concurrent.futures.ThreadPoolExecutor(1, "policy-request")
    self._waiting: list[_Request] = []
    self.start()

  def start(self) -> None:
    """A trial begins: the request in flight is waited for, the clock and counts start over."""
    self.wait()
    for request in self._waiting:
      _hand_over(request)
    self._waiting, self.step, self._next = [], -1, None
    self._delays: list[int] = []
    self._latencies: list[float] = []
    self._overruns, self._overrun_s = 0, 0.0

  def submit(self, fn, *args, **kwargs) -> concurrent.futures.Future:
    sent = self._clock()
    running = self._pool.submit(_call, fn, args, kwargs, self._clock)
    request = _Request(concurrent.futures.Future(), running, self.step, sent)
    self._waiting.append(request)
    return request.future

  def begin_step(self) -> None:
    """A control step begins: waits for its time, then lets in the replies that have arrived."""
    now = self._clock()
    if self._next is None:  # the trial's first step starts the clock
      self._next = now
    elif now < self._next:
      self._sleep(self._next - now)
    elif now > self._next:
      self._overruns += 1
      self._overrun_s += now - self._next
      self._next = now
    self._next += self.period
    self.step += 1
    arrived = [r.running.done() for r in self._waiting]  # once: a reply may land meanwhile
    self._waiting, seen = (
      [r for r, a in zip(self._waiting, arrived, strict=True) if not a],
      [r for r, a in zip(self._waiting, arrived, strict=True) if a],
    )
    for request in seen:
      self._delays.append(self.step - request.step)
      self._latencies.append(_hand_over(request) - request.sent)

  def tick(self) -> None:
    """A control step ended (nothing to do: `begin_step` keeps the clock)."""

  def wait(self) -> None:
    """Blocks until every request in flight has its reply (arrived, not yet seen)."""
    concurrent.futures.wait([r.running for r in self._waiting])

  def measured(self) -> dict:
    """The running trial's measurements, as `TrialStats` fields."""
    return {
      "delay_steps_measured": tuple(self._delays),
      "latency_ms": tuple(1e3 * s for s in self._latencies),
      "overruns": self._overruns,
      "overrun_ms": 1e3 * self._overrun_s,
    }

  def close(self) -> None:
    """Stops the request thread (after the request in flight, if any)."""
    self._pool.shutdown(wait=True)


def _call(fn, args, kwargs, clock) -> tuple[bool, Any, float]:
  """fn's outcome (an exception too, delivered with the reply) and the clock time it came."""
  try:
    outcome = (True, fn(*args, **kwargs))
  except Exception as e:
    outcome = (False, e)
  return (*outcome, clock())


def _hand_over(request: _Request) -> float:
  """Completes the broker's future with the arrived reply. -> the reply's arrival time"""
  ok, value, arrived = request.running.result()
  if ok:
    request.future.set_result(value)
  else:
    request.future.set_exception(value)
  return arrived


@dataclasses.dataclass(frozen=True)
class TrialStats:
  seam_jump_mm: float | None  # mean over the trial's chunk switches; None without a switch
  seams: int
  step_mm: float  # mean xyz motion of the targets per step (the scale of a seam jump)
  held_steps: int  # steps without an action of the running chunk (waiting for a reply)
  # Real latency only (`RealLatencyExecutor`; None with an injected delay):
  delay_steps_measured: tuple[int, ...] | None = None  # per reply: steps from request to seen
  latency_ms: tuple[float, ...] | None = None  # per reply: wall time from request to arrival
  overruns: int | None = None  # steps that began late (the rate could not be kept)
  overrun_ms: float | None = None  # their lateness in all


NOISE_BASE = 1_000_000  # evaluation seed s's trials draw noise from seeds NOISE_BASE * s + ...
TRIAL_NOISE_STRIDE = 1000  # noise seeds per trial: query k of trial j uses seed + 1000 j + k


class DelayedBroker:
  """An `AsyncChunkBroker` whose replies arrive `delay_steps` steps late, or with `rate_hz` (and
  `delay_steps` None) as late as the server really takes at that control rate (a
  `RealLatencyExecutor`); keeps `TrialStats`.

  It has the synchronous broker's interface (`reset`, `act`), so `evaluate.run_trial` drives it.
  With an int `seed`, the j-th trial (j-th `reset`) draws query k's noise from seed
  `seed + TRIAL_NOISE_STRIDE * j + k`: the same for every mode and delay (paired), and different
  from trial to trial, so that the trials of a cell are independent draws.
  """

  def __init__(
    self,
    client: Any,
    execution: str,
    delay_steps: int | None,
    *,
    seed: int | None = 0,
    count: int = evaluate_lib.COUNT,
    prefix_mode: str = "soft",
    rate_hz: float | None = None,
  ):
    from controlvla_client import AsyncChunkBroker

    if execution not in EXECUTIONS:
      raise ValueError(f"execution must be one of {EXECUTIONS}, got {execution!r}")
    if (delay_steps is None) == (rate_hz is None):
      raise ValueError(
        f"give an injected delay_steps or a real-latency rate_hz, not both or neither; got "
        f"delay_steps={delay_steps}, rate_hz={rate_hz}"
      )
    horizon = int(client.metadata["action_horizon"])
    self.executor = (
      StepDelayExecutor(delay_steps) if rate_hz is None else RealLatencyExecutor(rate_hz)
    )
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
    self.executor.start()

  @property
  def seam_jumps(self) -> list[np.ndarray]:
    """The running trial's chunk switches (sim/smoothness.py reads when they happen)."""
    return self.broker.seam_jumps

  def act(self, frame: dict) -> np.ndarray:
    self.executor.begin_step()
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
        **self.executor.measured(),
      )
    )
    self._actions = []

  def close(self) -> None:
    """Stops a real-latency executor's request thread."""
    if isinstance(self.executor, RealLatencyExecutor):
      self.executor.close()


def evaluate_delayed(
  run_dir: str,
  task: str,
  trials: int,
  *,
  execution: str,
  delay_steps: int | None,
  seed: int = 0,
  prefix_mode: str = "soft",
  url: str | None = None,
  rate_hz: float | None = None,
  **kwargs,
) -> tuple[evaluate_lib.EvalResult, list[TrialStats]]:
  """`evaluate.evaluate` with the delay and execution mode injected (or, with `rate_hz` and
  `delay_steps` None, the server's real latency at that control rate; `DelayedBroker`); query k
  of trial j uses noise seed NOISE_BASE * seed + 1000 j + k. A request still in flight when the
  evaluation closes its client finishes on its thread (the client reconnects for it) and is
  dropped; with real latency the server started here stays up until then.
  -> (the result, one TrialStats per trial)."""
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
        rate_hz=rate_hz,
      )
    )
    return made[-1]

  with contextlib.ExitStack() as stack:
    if rate_hz is not None and url is None:
      url = stack.enter_context(
        evaluate_lib.ServedRun(run_dir, kwargs.get("step"), kwargs.get("serve_jpeg_quality"))
      )
    try:
      result = evaluate_lib.evaluate(
        run_dir, task, trials, seed=seed, make_broker=make, url=url, **kwargs
      )
    finally:
      for broker in made:
        broker.close()
  made[0].finish()
  return result, made[0].trials


def stats_record(stats: list[TrialStats]) -> dict:
  """Per-trial statistics as JSON-ready lists."""
  return {
    "seam_jump_mm": [s.seam_jump_mm for s in stats],
    "seams": [s.seams for s in stats],
    "step_mm": [s.step_mm for s in stats],
    "held_steps": [s.held_steps for s in stats],
    **(
      {
        "delay_steps_measured": [list(s.delay_steps_measured) for s in stats],
        "overruns": [s.overruns for s in stats],
      }
      if stats and stats[0].delay_steps_measured is not None
      else {}
    ),
  }


def describe(stats: list[TrialStats]) -> str:
  """One line: the mean seam jump, motion per step and held steps over the trials."""
  jumps = [s.seam_jump_mm for s in stats if s.seam_jump_mm is not None]
  seam = f"{np.mean(jumps):.2f} mm" if jumps else "-"
  return (
    f"seam jump {seam} (motion per step {np.mean([s.step_mm for s in stats]):.2f} mm), "
    f"held {np.mean([s.held_steps for s in stats]):.1f} steps per trial"
    + (_describe_measured(stats) if stats and stats[0].delay_steps_measured is not None else "")
  )


def _describe_measured(stats: list[TrialStats]) -> str:
  delays = [d for s in stats for d in s.delay_steps_measured]
  latencies = [x for s in stats for x in s.latency_ms]
  measured = (
    f"measured delay {np.mean(delays):.1f} steps (max {max(delays)}), "
    f"latency {np.mean(latencies):.0f} ms"
    if delays
    else "no reply seen"
  )
  overruns = sum(s.overruns for s in stats)
  late = f"{overruns} steps late by {sum(s.overrun_ms for s in stats):.0f} ms in all"
  return f"; {measured}; {late if overruns else 'no overrun'}"
