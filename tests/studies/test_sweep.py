"""One-factor sweeps: each arm is the base experiment on the sweep's data and budget with its one
change; an execution-only arm evaluates another arm's runs; `--arms` runs only the named arms;
end to end at the smallest scale, a sweep trains, evaluates at its curve's steps and resumes."""

import argparse
import dataclasses
import pathlib

import pytest

from controlvla_jax.errors import UserError
from controlvla_jax.sim import evaluate
from controlvla_jax.studies import sweep as sweep_lib


def _lr(lr):
  return lambda cfg: dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=lr))


def _sweep(tmp_path, **kw):
  arms = (
    sweep_lib.Arm("base", "nothing"),
    sweep_lib.Arm("fast", "lr 1e-2", _lr(1e-2), curve=(1,)),
    sweep_lib.Arm("count4", "4 actions per chunk", count=4, trained_as="fast"),
  )
  base = dict(
    out_dir=str(tmp_path / "sweep"),
    base=str(pathlib.Path(__file__).with_name("tiny_one_layer.py")),  # tiny, one layer deep
    task="reach-v3",
    arms=arms,
    demos=2,
    seeds=(0,),
    trials=1,
    steps=2,
    batch_size=2,
    max_steps=4,
    image_size=32,
    workers=1,  # collection in this process (tests/sim/test_collect.py covers the workers)
  )
  return sweep_lib.SweepConfig(**{**base, **kw})


def test_each_arm_is_the_base_on_the_sweeps_data_with_its_one_change(tmp_path):
  sweep = _sweep(tmp_path)
  base, fast, count4 = (sweep_lib.arm_config(sweep, a, 3) for a in sweep.arms)
  assert base.train.steps == 2 and base.data.seed == 3 and base.train.seed == 3
  assert base.data.datasets[0].split == "train[:2]" and base.model.vision.image_size == 32
  assert fast.optim.lr == 1e-2 and base.optim.lr != 1e-2
  assert fast.train.checkpoint_every == 1  # every curve step has its checkpoint
  assert count4.train.workdir == fast.train.workdir and count4.optim.lr == 1e-2
  assert sweep_lib.layout_base(sweep) == sweep_lib.VALIDATION_LAYOUTS
  assert sweep_lib.layout_base(_sweep(tmp_path, layouts="test")) == evaluate.EVAL_SEED_OFFSET
  with pytest.raises(ValueError, match="layouts"):
    sweep_lib.layout_base(_sweep(tmp_path, layouts="train"))


def test_an_unknown_arm_is_refused_with_the_sweeps_arms(monkeypatch):
  from controlvla_jax.commands import sweep as command

  args = argparse.Namespace(config="sim_diagnosis", set=[], arms=["conv_wide", "nope"])
  with pytest.raises(UserError, match="no arm nope") as e:
    command.run(args)
  assert "conv_wide_sample" in e.value.hint


@pytest.mark.slow
def test_a_sweep_runs_only_the_named_arms_and_resumes(tmp_path):
  sweep = _sweep(tmp_path)
  sweep_lib.run(sweep, only=("fast", "count4"))
  rows = sweep_lib.results(sweep).rows()
  assert sorted((r["arm"], r["steps"]) for r in rows) == [
    ("count4", 2),
    ("fast", 1),
    ("fast", 2),
  ]
  assert all(r["trials"] == 1 and r["layouts"] == "validation" for r in rows)
  table = (tmp_path / "sweep" / "table.md").read_text()
  assert "| fast | lr 1e-2 | 1 |" in table and "| base |" not in table
  sweep_lib.run(sweep, only=("fast", "count4"))  # done: nothing trains or evaluates again
  assert len(sweep_lib.results(sweep).rows()) == 3


def test_edit_and_chain_change_one_section_each():
  from controlvla_jax import config as config_lib

  base = config_lib.get("sim")
  change = sweep_lib.chain(
    sweep_lib.edit("model.vision", keypoints=32), sweep_lib.edit("data", action_stats="pooled")
  )
  got = change(base)
  assert got.model.vision.keypoints == 32 and got.data.action_stats == "pooled"
  assert got.model.denoiser == base.model.denoiser and got.train == base.train
  assert base.model.vision.keypoints != 32  # the base is untouched
  with pytest.raises(TypeError):
    sweep_lib.edit("model.vision", key_points=32)(base)
