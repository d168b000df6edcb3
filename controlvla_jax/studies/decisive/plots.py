"""The decisive study's figures, from its trial lines (studies/decisive/tables.py): the dose
response (main setting, in-domain test success against the prior's corpus size, with and
without the object branch) and the validation curves of the main setting's arms, each with its
selected step marked. Drawn with studies/plots.py's helpers."""

from __future__ import annotations

import pathlib

from controlvla_jax.studies import plots
from controlvla_jax.studies.decisive import decisions, tables

DOSE = "decisive_dose.png"
CURVES = "decisive_curves.png"


def dose_response(dose: dict, out: pathlib.Path) -> pathlib.Path:
  plt = plots.pyplot()
  fig, ax = plt.subplots(figsize=(5.5, 3.6))
  for line, points in dose.items():
    xs = [episodes for (_, episodes) in points]
    plots.success_curve(ax, xs, list(points.values()), line)
  ax.set_xscale("symlog", linthresh=100)
  return plots.finish(
    fig, ax, out, xlabel="prior corpus, episodes (0: from scratch)", ylabel="test success",
    ylim=(0, 1), title="Dose response (main setting, in-domain)",
  )  # fmt: skip


def validation_curves(runs: list, out: pathlib.Path) -> pathlib.Path:
  """`runs`: (run, curve, selected step, plateaued) of `tables.curves`."""
  plt = plots.pyplot()
  fig, ax = plt.subplots(figsize=(7, 4))
  for run, curve, step, _ in runs:
    steps = sorted(curve)
    name = f"{tables.arm_name(run)} lr {run.lr:g} {run.norm} s{run.seed}"
    plots.success_curve(ax, steps, [curve[s] for s in steps], name, alpha=0.8)
    ax.plot([step], [curve[step][0] / curve[step][1]], "k*", markersize=10)
  return plots.finish(
    fig, ax, out, legend_size=5, xlabel="training step", ylabel="validation success",
    ylim=(0, 1), title="Validation curves (star: the selected step)",
  )  # fmt: skip


def write(study, rows: list[dict]) -> list[pathlib.Path]:
  """Draws the figures the report links (where their lines exist)."""
  index = decisions.Index(study, rows)
  out = []
  if dose := tables.dose(index, rows):
    out.append(dose_response(dose, study.results / DOSE))
  main = decisions.settings(index).main
  mine = [c for c in tables.curves(index, rows) if main and c[0][:2] == (main.task, main.demos)]
  if mine:
    out.append(validation_curves(mine, study.results / CURVES))
  return out
