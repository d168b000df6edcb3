"""Bar plot of success rates with 95% intervals, the data-scaling curve, and the two helpers the
delay study's plot shares with them (a success curve with its intervals, saving a figure)."""

from __future__ import annotations

import pathlib

import numpy as np

from controlvla_jax.sim.evaluate import wilson_interval


def pyplot():
  """matplotlib.pyplot on the file-only backend (no display on a server or in CI)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt


def success_curve(ax, x, counts, label: str) -> None:
  """Success rates of (successes, trials) pairs against x, with 95% Wilson intervals."""
  p = np.array([k / n if n else 0.0 for k, n in counts])
  ci = np.array([wilson_interval(k, n) for k, n in counts])
  ax.errorbar(x, p, yerr=[p - ci[:, 0], ci[:, 1] - p], marker="o", capsize=3, label=label)


def save(fig, out: pathlib.Path) -> pathlib.Path:
  """Lays `fig` out, writes it at 110 dpi and closes it. -> out"""
  fig.tight_layout()
  fig.savefig(out, dpi=110)
  pyplot().close(fig)
  return out


def bars(study, stats: dict, out: pathlib.Path) -> pathlib.Path:
  from controlvla_jax.sim.report import LABELS

  plt = pyplot()
  cols = [(t, d) for t in study.eval_tasks for d in study.demos]
  width = 0.8 / max(len(study.variants), 1)
  fig, ax = plt.subplots(figsize=(max(6, 2.2 * len(cols) + 2), 4))
  for i, v in enumerate(study.variants):
    rate, err = [], [[], []]
    for c in cols:
      k, n = stats.get((*c, v), (0, 0))
      lo, hi = wilson_interval(k, n)
      p = k / n if n else 0.0
      rate.append(p)
      err[0].append(p - lo)
      err[1].append(hi - p)
    x = np.arange(len(cols)) + (i - (len(study.variants) - 1) / 2) * width
    ax.bar(x, rate, width, yerr=err, capsize=3, label=LABELS.get(v, v))
  ax.set_xticks(np.arange(len(cols)), [f"{t}\n{d} demos" for t, d in cols], fontsize=8)
  ax.set(ylabel="success rate", ylim=(0, 1), title=f"Meta-World few-shot ({study.camera})")
  ax.legend(fontsize=7, ncols=2)
  ax.grid(axis="y", alpha=0.3)
  return save(fig, out)


def scaling(study, stats: dict, out: pathlib.Path) -> pathlib.Path:
  from controlvla_jax.sim.report import LABELS

  plt = pyplot()
  fig, ax = plt.subplots(figsize=(5, 3.5))
  for v in study.scaling_variants:
    ks = [stats.get((study.scaling_task, d, v), (0, 0)) for d in study.scaling_demos]
    success_curve(ax, study.scaling_demos, ks, LABELS.get(v, v))
  ax.set(
    xlabel="demonstrations",
    ylabel="success rate",
    ylim=(0, 1),
    title=f"{study.scaling_task} ({study.camera})",
  )
  ax.legend(fontsize=8)
  ax.grid(alpha=0.3)
  return save(fig, out)
