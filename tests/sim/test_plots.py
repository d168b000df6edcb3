"""The study's figures from counts (no rollouts): the success curve's error bars are the Wilson
intervals, and both figures are written."""

import types

import numpy as np
import pytest

from controlvla_jax.sim import plots
from controlvla_jax.sim.evaluate import wilson_interval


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
