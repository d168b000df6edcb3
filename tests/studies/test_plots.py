"""The study's figures from counts (no rollouts): the success curve's error bars are the Wilson
intervals, and both figures are written."""

import dataclasses
import types

import numpy as np
import pytest

from controlvla_jax.sim.evaluate import wilson_interval
from controlvla_jax.studies import cells as cells_lib, losses, plots, study_config, tables


def test_success_curve_draws_the_rate_and_its_wilson_interval():
  fig, ax = plots.pyplot().subplots()
  plots.success_curve(ax, [1, 2, 3], [(3, 4), (0, 0), (10, 10)], "x")
  line = ax.lines[0]  # the point without trials (x = 2) is not drawn
  np.testing.assert_allclose(np.asarray(line.get_xdata(), float), [1, 3])
  np.testing.assert_allclose(line.get_ydata(), [0.75, 1.0])
  (bars,) = ax.collections  # the vertical error bars, one segment per point
  lo, hi = wilson_interval(3, 4)
  np.testing.assert_allclose(bars.get_segments()[0][:, 1], [lo, hi])
  assert ax.get_legend_handles_labels()[1] == ["x"]
  plots.pyplot().close(fig)


@pytest.mark.parametrize("figure", ["bars", "scaling"])
def test_the_study_figures_are_written(tmp_path, figure):
  study = types.SimpleNamespace(
    eval_tasks=["reach-v3"],
    demos=[5, 10],
    variants=["controlvla"],
    camera="corner",
    scaling_task="reach-v3",
    scaling_demos=[5, 10],
    scaling_variants=["controlvla", "dp_scratch"],
    finetune_steps=2000,
    seeds=(0, 1, 2),
    trials=30,
  )
  stats = {("reach-v3", 5, "controlvla"): (2, 4), ("reach-v3", 10, "controlvla"): (4, 4)}
  out = getattr(plots, figure)(study, stats, tmp_path / f"{figure}.png")
  assert out.stat().st_size > 1000


def test_a_cells_loss_curve_is_kept_with_the_results_and_outlives_its_run(tmp_path, monkeypatch):
  import json
  import shutil

  cfg = study_config.StudyConfig(
    out_dir=str(tmp_path / "study"),
    results_dir=str(tmp_path / "results"),
    eval_tasks=("a-v3",),
    demos=(10,),
    variants=("controlvla", "dp_scratch"),
    seeds=(0, 1),
  )
  run = cells_lib.cell_run(cfg, "a-v3", 10, "dp_scratch", 1)
  run.mkdir(parents=True)
  metrics = [{"step": 10, "loss": 0.5, "lr": 1e-3}, {"step": 20, "grad_norm": 1.0}]
  metrics.append({"step": 20, "loss": 0.25, "lr": 1e-3})
  (run / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
  losses.keep_all(cfg)
  assert losses.kept(cfg, run.name) == [(10, 0.5), (20, 0.25)]
  metrics.append({"step": 30, "loss": 0.125})  # the run goes on: the copy follows it
  (run / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
  losses.keep_all(cfg)
  assert losses.kept(cfg, run.name)[-1] == (30, 0.125)
  shutil.rmtree(run)  # the run folder is gone (another machine); the kept copy stays
  losses.keep_all(cfg)
  assert losses.kept(cfg, run.name) == [(10, 0.5), (20, 0.25), (30, 0.125)]
  assert (cfg.results / "loss" / f"{run.name}.jsonl").exists()
  legends = []
  save = plots.save
  monkeypatch.setattr(
    plots,
    "save",
    lambda fig, out: (
      legends.append([t.get_text() for t in fig.axes[0].get_legend().texts]) or save(fig, out)
    ),
  )
  rows = [
    {"stage": "main", "task": "a-v3", "demos": d, "variant": "dp_scratch", "seed": 1}
    | {"perturbation": None, "success": True}
    for d in (10, 20)
  ]
  figs = tables.figures(dataclasses.replace(cfg, demos=(10, 20)), rows)
  assert ("loss", ("a-v3", 20)) not in figs  # no run of 20 demos
  out = plots.draw(cfg, figs[("loss", ("a-v3", 10))], tmp_path)
  assert out.name == "loss_a_10.png" and out.exists()
  assert legends == [["Diffusion Policy, scratch, seed 1"]]  # the arm, with the seeds drawn
