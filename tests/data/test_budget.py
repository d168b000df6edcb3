"""A run's steps from its data (train.epochs), and the frame stride from the demos' frame rate."""

import dataclasses

import pytest

from controlvla_jax import config
from controlvla_jax.cli import main
from controlvla_jax.data import budget
from controlvla_jax.errors import UserError


def test_finetune_budget_from_windows(make_cfg, helpers, droidlike_dir, capsys, tmp_path):
  """801 epochs over the windows the pipeline makes (one per recorded step of every usable
  episode, after the checks and idle trimming) at the configured batch, whatever the stride."""
  cfg = make_cfg("relative_10d")
  cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=801.0, steps=7))
  # fixture: "moving" (T = 7) and "static" (T = 5) are usable; the other four are skipped
  assert budget.count_windows(cfg) == (2, 12)
  resolved, plan = budget.resolve(cfg)
  assert plan.steps == resolved.train.steps == -(-801 * 12 // cfg.data.batch_size)
  strided = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, frame_stride=3))
  assert budget.count_windows(strided) == (2, 12)  # a window at every raw step, as released
  trimmed = helpers.build_cfg(droidlike_dir, "relative_10d", name="droidlike", filter_idle=True)
  # 13 successful episodes of T = 8..12, the even ones losing 2 + 1 idle steps
  lengths = [8 + i % 5 - (3 if i % 2 == 0 else 0) for i in range(helpers.DROIDLIKE_EPISODES - 1)]
  assert budget.count_windows(trimmed) == (13, sum(lengths))
  untouched, none = budget.resolve(dataclasses.replace(cfg, train=config.TrainConfig(steps=9)))
  assert none is None and untouched.train.steps == 9
  # `info` prints the steps and how they were computed, counted in the data
  path = tmp_path / "budget_cfg.py"
  path.write_text(
    "import dataclasses\nfrom controlvla_jax import config as c\n"
    f"from controlvla_jax.models import config as mc\n"
    "def get_config():\n"
    "  return c.ExperimentConfig(model=mc.tiny(action_dim=10, proprio_dim=10),\n"
    f"    data=c.DataConfig(datasets=(c.DatasetSpec('fixture', {str(cfg.data.datasets[0].data_dir)!r}),),"
    " batch_size=4),\n"
    "    train=c.TrainConfig(epochs=801.0))\n"
  )
  assert main(["info", "--config", str(path)]) == 0
  out = capsys.readouterr().out
  assert "2,403 steps = ceil(801 epochs x 12 windows (2 demos) / batch 4)" in out, out


def test_frame_stride_follows_the_demos_rate():
  d = config.DataConfig(source_rate_hz=59.94, target_rate_hz=20.0)
  assert d.frame_stride == 3
  assert config.DataConfig(source_rate_hz=15.0, target_rate_hz=7.5).frame_stride == 2
  assert config.DataConfig(frame_stride=4).frame_stride == 4  # no rates: as configured
  with pytest.raises(UserError, match="whole frame stride"):
    config.DataConfig(source_rate_hz=15.0, target_rate_hz=6.0)
  paper = config.get("finetune_organize_toy")
  assert paper.data.frame_stride == 3 and paper.train.epochs == 801
  assert config.get("pretrain_droid").data.frame_stride == 2
