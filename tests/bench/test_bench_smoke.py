"""The quick bench path's FLOP counter against XLA's own counts, on the tiny denoiser."""

import pytest

from controlvla_jax.bench import flops, report, tasks
from controlvla_jax.models import config as mc


@pytest.fixture(scope="module")
def lowered():
  cfg = mc.tiny()
  task = tasks.denoiser_train_task(cfg, batch=4, memory=2)
  return cfg, task.step_fn.lower(task.state, task.batch)


def test_analytic_flops_match_the_lowered_dots(lowered):
  cfg, low = lowered
  analytic = flops.denoiser_train(cfg, 4, 2)
  dots = flops.stablehlo_dot_flops(low.as_text())
  # The count leaves out only the action embedding's input gradient (x_t needs none).
  assert abs(analytic - dots) / dots < 0.01, (analytic, dots)


def test_xla_cost_analysis_counts_at_least_the_matmuls(lowered):
  cfg, low = lowered
  xla = flops.xla_cost(low.compile())["flops"]
  analytic = flops.denoiser_train(cfg, 4, 2)
  # XLA counts elementwise work too (norms, GELU, dropout bits, AdamW): more, but not wildly.
  assert 0.99 * analytic <= xla <= 1.6 * analytic, (analytic, xla)


def test_ddim_chunk_is_memory_once_plus_every_step():
  cfg = mc.tiny()
  chunk = flops.ddim_chunk(cfg, 1, 5)
  time_kv = cfg.denoiser.depth * 2 * flops.dense(16, cfg.denoiser.width, cfg.denoiser.width)
  assert chunk == flops.memory_kv(cfg, 1, 5) + time_kv + 16 * flops.denoiser_step(
    cfg, 1, 5, time_kv=False
  )
  assert flops.memory_kv(cfg, 1, 0) == 0


def test_report_judges_the_optimizer_ratio():
  r = {
    "optimizer": {
      "config": "paper",
      "ratio": 9.0,
      "branch": {"opt_state_bytes": 1e6, "floor_bytes": 1e6},
      "full": {"opt_state_bytes": 9e6, "floor_bytes": 9e6},
    }
  }
  (row,) = report.memory_rows(r)
  assert row[-1] == "MISSED"
  r["optimizer"]["ratio"] = 12.0
  assert report.memory_rows(r)[0][-1] == "met"
  r["optimizer"]["config"] = "tiny"  # the target is the paper policy's only
  assert report.memory_rows(r)[0][-1] == "-"
