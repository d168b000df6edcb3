"""Preemption: SIGTERM (a preempted TPU VM, Slurm's grace period) or SIGINT stops a run at a step
boundary, with a checkpoint of that step and its data position, and exit status 0.

One process: the first signal sets a flag and says so on stderr; the loop finishes the step it is
in, saves it, waits for the save and exits with one line naming what to rerun. The first signal
also puts both signals back to their default action, so a second one ends the process at once,
by the kernel, even while the main thread is inside a compiled step: nothing it can interrupt is
corrupted, since orbax writes a step into a temporary folder that it renames only when complete
(a resume ignores the rest), and a metrics line cut short is dropped on resume
(metrics.read_rows).

Several processes must save the same step. `jax.distributed.initialize` installs JAX's preemption
sync manager, which catches SIGTERM, tells the coordination service, and gives every process the
same safe step (`multihost_utils.reached_preemption_sync_point`: a host-local check, called at
every step, no device sync). SIGINT is handed to it as SIGTERM; once the safe step is reached a
second signal of either kind ends the process at once (before it, a second SIGTERM is JAX's).
"""

from __future__ import annotations

import os
import signal
import threading

import jax

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Preempted(SystemExit):
  """Raised after the preemption checkpoint is written: the process exits 0 (SystemExit), and
  `message` is the one line to show."""

  def __init__(self, message: str):
    super().__init__(0)
    self.message = message


class Guard:
  """A context that turns SIGTERM / SIGINT into a stop at the next step boundary."""

  def __init__(self):
    self.signum: int | None = None
    self._old: dict[int, object] = {}

  def __enter__(self) -> Guard:
    if threading.current_thread() is threading.main_thread():  # else Python delivers none
      # JAX's own SIGTERM handler must stay in place where several processes agree on a step.
      self._install((signal.SIGINT,) if jax.process_count() > 1 else SIGNALS)
    return self

  def __exit__(self, *exc) -> None:
    for s, old in self._old.items():
      if old is not None:  # None: a handler installed outside Python (JAX's), not restorable
        signal.signal(s, old)
    self._old.clear()

  def _install(self, signals, handler=None) -> None:
    for s in signals:
      old = signal.signal(s, self._handle if handler is None else handler)  # SIG_DFL is 0
      self._old.setdefault(s, old)

  def _handle(self, signum, frame) -> None:
    del frame
    self.signum = signum
    self._install(list(self._old), signal.SIG_DFL)  # a second signal: the default, at once
    name = signal.Signals(signum).name
    os.write(2, f"{name}: stopping after this step, with a checkpoint of it\n".encode())
    if jax.process_count() > 1 and signum != signal.SIGTERM:
      os.kill(os.getpid(), signal.SIGTERM)  # JAX's handler starts the agreement

  def stop_at(self, step: int) -> bool:
    """True at the step this run must save and stop at (the same step on every process)."""
    if jax.process_count() == 1:
      return self.signum is not None
    from jax.experimental import multihost_utils

    if not multihost_utils.reached_preemption_sync_point(step):
      return False
    self.signum = self.signum or signal.SIGTERM
    if threading.current_thread() is threading.main_thread():
      self._install(SIGNALS, signal.SIG_DFL)  # from here a second signal ends it at once
    return True

  def describe(self, step: int, workdir) -> str:
    name = signal.Signals(self.signum).name if self.signum else "a preemption notice"
    return (
      f"stopped by {name} after step {step}: checkpoint {step} saved in {workdir}; "
      "rerun the same command to resume"
    )
