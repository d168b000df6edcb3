"""Metrics to a JSONL file and to TensorBoard, and the loss-curve plot refreshed at each checkpoint."""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib

import jax

from controlvla_jax.errors import UserError


class NonFiniteLossError(UserError, RuntimeError):
  """The loss became NaN or inf; the CLI reports it in one line."""


class MetricsWriter:
  """Appends one JSON line per record; mirrors scalars to TensorBoard when TF is importable."""

  def __init__(self, workdir: pathlib.Path, enabled: bool = True, tensorboard: bool = True):
    self.enabled = enabled
    self.path = workdir / "metrics.jsonl"
    self._tb = None
    if enabled and tensorboard:
      try:
        import tensorboard  # noqa: F401  tf.summary writes nothing without it
        import tensorflow as tf  # the pipeline has imported it already; CPU only

        self._tb = tf.summary.create_file_writer(str(workdir / "tensorboard"))
      except ImportError:
        self._tb = None  # metrics.jsonl still has every record

  def write(self, step: int, scalars: dict[str, float]) -> None:
    if not self.enabled:
      return
    append(self.path, json.dumps({"step": step, **scalars}) + "\n")
    if self._tb is not None:
      import tensorflow as tf

      with self._tb.as_default(step=step):
        for k, v in scalars.items():
          tf.summary.scalar(k, v)

  def close(self) -> None:
    if self._tb is not None:
      self._tb.flush()


def append(path: pathlib.Path, line: str) -> None:
  """Appends `line`; an OSError (a full disk) cuts the file back to its size before, so no half
  record stays, and is raised as one UserError."""
  size = path.stat().st_size if path.exists() else None
  try:
    with path.open("a") as f:
      f.write(line)
  except OSError as e:
    with contextlib.suppress(OSError):
      if size is None:
        path.unlink(missing_ok=True)
      else:
        os.truncate(path, size)
    raise UserError(
      f"could not append to {path}: {e.strerror or e} (errno {e.errno}); it is as it was before",
      "free disk space (or fix the file system), then rerun the same command to resume",
    ) from None


def drop_after(path: pathlib.Path, step: int) -> None:
  """Drops the records after `step` (logged past the checkpoint a resume starts from), so that a
  resumed run's metrics.jsonl has every step once and the loss plot never zig-zags."""
  if not path.exists() or jax.process_index() != 0:
    return
  rows = read_rows(path)
  kept = [r for r in rows if r["step"] <= step]
  if len(kept) != len(path.read_text().splitlines()):
    path.write_text("".join(json.dumps(r) + "\n" for r in kept))


def read_rows(path: pathlib.Path) -> list[dict]:
  """The records of metrics.jsonl; a line cut short by a killed process is skipped."""
  rows = []
  for line in path.read_text().splitlines():
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError:
      continue
  return [r for r in rows if isinstance(r, dict) and "step" in r]


def loss_line(step: int, total: int, scalars: dict[str, float], steps_per_s: float) -> str:
  """'step 200/300  loss 0.0412  lr 2.9e-04  3.10 steps/s': what the bar shows, for log files."""
  return (
    f"step {step}/{total}  loss {scalars['loss']:.4f}  lr {scalars.get('lr', 0.0):.2e}  "
    f"{steps_per_s:.2f} steps/s"
  )


def check_finite(step: int, scalars: dict[str, float]) -> None:
  """The host-side check of a loss already read back (the seed ensemble's loop; the trainer's
  single run checks on device instead, training/divergence.py)."""
  if not math.isfinite(scalars["loss"]):
    raise NonFiniteLossError(
      f"loss is {scalars['loss']} at step {step}; the run stops here and its last checkpoint "
      "(before this step) is kept",
      "lower optim.lr, check the data (`controlvla stats`), or resume",
    )


def plot_loss(jsonl: pathlib.Path, out_png: pathlib.Path, title: str = "") -> pathlib.Path | None:
  """Loss (log scale) and learning rate against step, from metrics.jsonl. The file is replaced
  whole (written beside it, then renamed), so a reader never opens half a PNG."""
  if not jsonl.exists():
    return None
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows = read_rows(jsonl)
  if not rows:
    return None
  steps = [r["step"] for r in rows]
  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.5))
  ax1.plot(steps, [r["loss"] for r in rows])
  ax1.set_yscale("log")
  ax1.set(xlabel="step", ylabel="diffusion loss", title=title or "training loss")
  ax1.grid(alpha=0.3)
  ax2.plot(steps, [r["lr"] for r in rows], color="tab:orange")
  ax2.set(xlabel="step", ylabel="learning rate", title="schedule")
  ax2.grid(alpha=0.3)
  fig.tight_layout()
  partial = out_png.with_name(out_png.name + ".partial")
  fig.savefig(partial, dpi=100, format="png")
  plt.close(fig)
  os.replace(partial, out_png)
  return out_png
