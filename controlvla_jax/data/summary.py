"""Bad-data accounting: what the pipeline skipped, and why, as one summary line per pass.

Bad data never stops a run: unreadable records, empty or one-step episodes, failed episodes
(when filtering), non-finite numbers and undecodable frames are skipped and counted here, and so
are the idle steps trimmed from episodes (data.filter_idle); the reader ends each pass over a
dataset with one line (a warning when something was skipped). A pass that a resume entered half
way through is "partial": the episodes before its start were counted by the run before.
"""

from __future__ import annotations

import collections
import logging
import threading

log = logging.getLogger("controlvla_jax.data")


class Summary:
  """Counters of one dataset on one process; the episode stage calls it once per episode."""

  def __init__(self, name: str, expected_episodes: int, process: str = ""):
    self.name, self.expected, self.process = name, expected_episodes, process
    self.epoch = 0  # passes closed by this process
    self.pass_windows = 0  # windows of the pass closed last
    self.totals: collections.Counter = collections.Counter()  # over all passes
    self._pass: collections.Counter = collections.Counter()  # this pass
    self._lock = threading.Lock()  # frames are decoded by parallel workers
    self.lines: list[str] = []  # every pass's line
    self._first: tuple = ()  # what the first pass skipped
    self.bad_files: dict[str, str] = {}  # corrupt shards skipped (data.bad_shards="skip")

  @property
  def episodes_read(self) -> int:
    """Episodes that reached the episode stage, over all passes so far."""
    return self.totals["episodes_read"] + self._pass["episodes_read"]

  def episode(self, reason: str | None, windows: int, idle_steps: int = 0) -> None:
    with self._lock:
      self._pass["episodes_read"] += 1
      self._pass["idle_steps"] += idle_steps
      if reason:
        self._pass[reason] += 1
      else:
        self._pass["episodes_used"] += 1
        self._pass["windows"] += windows

  def bad_shard(self, name: str, what: str) -> None:
    """A shard that came out short: warned about once, then counted in each pass's line."""
    with self._lock:
      first = name not in self.bad_files
      self.bad_files[name] = what
    if first:
      log.warning("data %s%s: skipping the unreadable records of %s", self.name, self.process, what)

  def bad_frames(self) -> None:
    with self._lock:
      self._pass["windows_bad_frames"] += 1
      self.totals["windows_bad_frames"] += 1

  def end_pass(self, epoch: int | None = None, partial: bool = False) -> str:
    """Closes a pass (`epoch`, 0-based; default: the next one): counts the records that never
    arrived as unreadable (not in a partial pass), logs one line and returns it.

    A pass that skipped exactly what the first pass skipped is logged at debug level only, so a
    few-shot run over a small dataset does not repeat the same line every few steps.
    """
    with self._lock:
      self.epoch = self.epoch + 1 if epoch is None else epoch + 1
      c = self._pass
      if not partial:
        c["unreadable"] += max(self.expected - c["episodes_read"], 0)
      quiet = ("episodes_read", "episodes_used", "windows", "windows_bad_frames", "idle_steps")
      skipped = {k: v for k, v in sorted(c.items()) if v and k not in quiet}
      self.totals.update({k: v for k, v in c.items() if k != "windows_bad_frames"})
      detail = ", ".join(f"{k} {v}" for k, v in skipped.items())
      of = f"{c['episodes_read']} read since the resume" if partial else str(self.expected)
      line = (
        f"data {self.name}{self.process} pass {self.epoch}: "
        f"{c['episodes_used']}/{of} episodes used, {c['windows']} windows; "
        f"skipped {sum(skipped.values())} episodes"
        + (f" ({detail})" if skipped else "")
        + (f"; {c['idle_steps']} idle steps trimmed" if c["idle_steps"] else "")
        + f"; {c['windows_bad_frames']} windows with undecodable frames"
        + (f"; {len(self.bad_files)} corrupt shards skipped" if self.bad_files else "")
      )
      bad = bool(skipped or c["windows_bad_frames"])
      first = len(self.lines) == 0
      repeat = not first and (skipped, c["windows_bad_frames"]) == self._first
      if first:
        self._first = (skipped, c["windows_bad_frames"])
      self.pass_windows = c["windows"]
      self._pass = collections.Counter()
      self.lines.append(line)
    (log.debug if repeat else log.warning if bad else log.info)(line)
    return line
