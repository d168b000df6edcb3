"""The study's figures: success rates with 95% intervals, the data-scaling curve, the pilot's and
the compute-matched arm's curves, training losses; `write` draws every figure the report links
(studies/tables.py `figures`). And the two helpers the delay study's plot shares with them (a
success curve with its intervals, saving a figure)."""

from __future__ import annotations

import pathlib

import numpy as np

from controlvla_jax.sim.evaluate import wilson_interval
from controlvla_jax.studies.tables import Figure, figures
from controlvla_jax.studies.variants import BASELINE, LABELS, MATCHED


def pyplot():
  """matplotlib.pyplot on the file-only backend (no display on a server or in CI)."""
  import matplotlib  # about a second to import: only where a figure is drawn

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt


def success_curve(ax, x, counts, label: str, **style) -> None:
  """Success rates of (successes, trials) pairs against x, with 95% Wilson intervals; a point
  without trials (not run yet) is left out, not drawn as a zero."""
  kept = [(xi, k, n) for xi, (k, n) in zip(x, counts, strict=True) if n]
  xs = [xi for xi, _, _ in kept]
  p = np.array([k / n for _, k, n in kept])
  ci = np.array([wilson_interval(k, n) for _, k, n in kept]).reshape(-1, 2)
  ax.errorbar(xs, p, yerr=[p - ci[:, 0], ci[:, 1] - p], marker="o", capsize=3, label=label, **style)


def save(fig, out: pathlib.Path) -> pathlib.Path:
  """Lays `fig` out, writes it at 110 dpi and closes it. -> out"""
  fig.tight_layout()
  fig.savefig(out, dpi=110, bbox_inches="tight")  # a legend outside the axes stays in
  pyplot().close(fig)
  return out


def finish(fig, ax, out: pathlib.Path, legend_size: float = 8, **axes) -> pathlib.Path:
  """Sets the axes' labels and limits (`axes`), a legend and a light grid, then saves. -> out"""
  ax.set(**axes)
  ax.legend(fontsize=legend_size)
  ax.grid(alpha=0.3)
  return save(fig, out)


def _run(study) -> str:
  """The budget, seeds and trials behind a study figure, for its title."""
  seeds = ", ".join(str(s) for s in study.seeds)
  return f"B = {study.finetune_steps} steps, seeds {seeds} x {study.trials} trials"


def bars(study, stats: dict, out: pathlib.Path) -> pathlib.Path:
  """Success rate of every arm on every (task, demos), with 95% intervals; an arm a column did not
  run is left out of it."""

  plt = pyplot()
  cols = [(t, d) for t in study.eval_tasks for d in study.demos]
  width = 0.8 / max(len(study.variants), 1)
  fig, ax = plt.subplots(figsize=(max(6, 2.2 * len(cols) + 2), 4))
  for i, v in enumerate(study.variants):
    xs, rate, err = [], [], [[], []]
    for j, c in enumerate(cols):
      k, n = stats.get((*c, v), (0, 0))
      if not n:
        continue
      lo, hi = wilson_interval(k, n)
      xs.append(j + (i - (len(study.variants) - 1) / 2) * width)
      rate.append(k / n)
      err[0].append(k / n - lo)
      err[1].append(hi - k / n)
    ax.bar(xs, rate, width, yerr=err, capsize=3, label=LABELS.get(v, v))
  ax.set_xticks(np.arange(len(cols)), [f"{t}\n{d} demos" for t, d in cols], fontsize=8)
  ax.set(
    ylabel="success rate", ylim=(0, 1), title=f"Meta-World few-shot ({study.camera}), {_run(study)}"
  )
  # Below the axes: inside, the legend of many arms hides their bars.
  ax.legend(fontsize=7, ncols=2, loc="upper center", bbox_to_anchor=(0.5, -0.16))
  ax.grid(axis="y", alpha=0.3)
  return save(fig, out)


def scaling(study, stats: dict, out: pathlib.Path) -> pathlib.Path:
  """The data-scaling curve: each scaling arm's pooled success against the demo count."""
  plt = pyplot()
  fig, ax = plt.subplots(figsize=(5, 3.5))
  for v in study.scaling_variants:
    ks = [stats.get((study.scaling_task, d, v), (0, 0)) for d in study.scaling_demos]
    success_curve(ax, study.scaling_demos, ks, LABELS.get(v, v))
  ax.set_xticks(list(study.scaling_demos))
  return finish(
    fig,
    ax,
    out,
    8,
    xlabel="demonstrations (an unfinished point is left out)",
    ylabel="success rate, pooled",
    ylim=(0, 1),
    title=f"{study.scaling_task} ({study.camera}), {_run(study)}",
  )


def matched_curve(study, curve: dict, out: pathlib.Path) -> pathlib.Path:
  """`tables.matched_curve`: the compute-matched arm's success against its training steps, one
  line per seed, with ControlVLA and the scratch arm at B of the same seed as markers at B."""

  plt = pyplot()
  fig, ax = plt.subplots(figsize=(5.5, 3.5))
  for i, (seed, c) in enumerate(curve.items()):
    steps = list(c["curve"])
    success_curve(
      ax,
      steps,
      list(c["curve"].values()),
      f"{LABELS[MATCHED]}, seed {seed}",
      color=f"C{3 * i}",
    )
    for v, marker in (("controlvla", "*"), (BASELINE, "s")):
      if v in c:
        k, n = c[v]
        ax.plot(
          [study.finetune_steps],
          [k / n],
          marker,
          ms=9,
          color=f"C{3 * i + (1 if v == 'controlvla' else 2)}",
          label=f"{LABELS[v]} at B, seed {seed}",
        )
  ax.axvline(study.finetune_steps, color="gray", ls="--", lw=1)
  return finish(
    fig,
    ax,
    out,
    6,
    xlabel=f"training steps (batch {study.batch_size})",
    ylabel="test success",
    ylim=(0, 1),
    title=f"{study.eval_tasks[0]}, {study.demos[0]} demos ({study.camera}): scratch vs steps",
  )


def pilot(study, stats: dict, out: pathlib.Path) -> pathlib.Path:
  """The pilot's curve: the from-scratch baseline's validation success against its budget, per
  candidate task; `stats` maps (task, steps) -> (successes, trials)."""
  plt = pyplot()
  fig, ax = plt.subplots(figsize=(5.5, 3.5))
  steps = sorted(study.pilot_steps)
  for t in study.pilot_tasks:
    success_curve(ax, steps, [stats.get((t, s), (0, 0)) for s in steps], t)
  if study.eval_tasks and study.finetune_steps in steps:
    ax.axvline(study.finetune_steps, color="gray", ls="--", lw=1, label="B")
  ax.axhspan(0.15, 0.70, color="green", alpha=0.06)
  return finish(
    fig,
    ax,
    out,
    7,
    xlabel=f"training steps (batch {study.batch_size})",
    ylabel="validation success",
    ylim=(0, 1),
    title=f"pilot: Diffusion Policy from scratch, {study.pilot_demos} demos ({study.camera})",
  )


def loss_curves(study, task: str, demos: int, curves: dict, out: pathlib.Path) -> pathlib.Path:
  """Training loss of every arm's runs on one (task, demos), one colour per arm, one line per
  seed; `curves` maps variant -> {seed: [(step, loss), ...]} (`tables.loss_seeds`), and each
  arm's label names the seeds drawn."""
  plt = pyplot()
  fig, ax = plt.subplots(figsize=(6, 3.5))
  for i, (v, by_seed) in enumerate(curves.items()):
    seeds = ", ".join(str(s) for s in by_seed)
    label = f"{LABELS.get(v, v)}, seed{'s' if len(by_seed) > 1 else ''} {seeds}"
    for j, curve in enumerate(by_seed.values()):
      steps, loss = zip(*curve, strict=True)
      ax.plot(steps, loss, color=f"C{i}", lw=0.8, alpha=0.8, label=None if j else label)
  return finish(
    fig,
    ax,
    out,
    5,
    xlabel="step",
    ylabel="training loss",
    yscale="log",
    title=f"{task}, {demos} demos ({study.camera}): training loss",
  )


def draw(study, fig: Figure, folder: pathlib.Path) -> pathlib.Path:
  """One of the report's figures, at `folder / fig.name`."""
  out = pathlib.Path(folder) / fig.name
  if fig.kind == "loss":
    return loss_curves(study, *fig.key, fig.data, out)
  drawing = {"pilot": pilot, "matched_curve": matched_curve, "bars": bars, "scaling": scaling}
  return drawing[fig.kind](study, fig.data, out)


def write(study, rows: list[dict]) -> list[pathlib.Path]:
  """Draws every figure the report of `rows` links, into the study's results folder."""
  return [draw(study, fig, study.results) for fig in figures(study, rows).values()]
