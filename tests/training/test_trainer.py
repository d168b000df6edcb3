"""Trainer facts: the exact trainable set, frozen bits, optimizer-state size, bitwise resume."""

import pathlib
import re

import jax
import numpy as np
import pytest
from flax import nnx

from controlvla_jax import config as config_lib
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.nnx_utils import flat_state
from controlvla_jax.serving.policy import identity_norm_stats
from controlvla_jax.training import (
  metrics as metrics_lib,
  optimizer as optimizer_lib,
  state as state_lib,
  trainable,
  trainer,
)

DEPTH = 2  # tiny denoiser layers
# The runs below train a one-layer encoder and denoiser: what they prove holds at any depth, and a
# layer fewer is about half of each compile.
ONE_LAYER = ["model.vision.depth=1", "model.denoiser.depth=1"]


def tiny_cfg(workdir, **train):
  overrides = [
    f"train.workdir={workdir}",
    "train.steps=4",
    "train.log_every=1",
    "train.checkpoint_every=2",
    "data.batch_size=2",
    "optim.warmup_steps=1",
  ]
  overrides += [f"train.{k}={v}" for k, v in train.items()]
  return config_lib.get("tiny_finetune", overrides)


def expected_object_branch_paths():
  cnn = [
    f"object_encoder/shape_cnns/{k}/{m}/{p}"
    for k in range(2)
    for m, ps in (
      ("conv1", ("kernel", "bias")),
      ("norm1", ("scale", "bias")),
      ("conv2", ("kernel", "bias")),
      ("norm2", ("scale", "bias")),
      ("fc", ("kernel", "bias")),
    )
    for p in ps
  ]
  enc = cnn + ["object_encoder/object_embed", "object_encoder/empty_embed"]
  ctrl = [
    f"denoiser/layers/{i}/cross_attn/{m}/{p}"
    for i in range(DEPTH)
    for m in ("key_z", "value_z")
    for p in ("kernel", "bias")
  ]
  return set(enc + ctrl + ["denoiser/control_pos"])


def _paths(state):
  return set(flat_state(state))


def test_exact_trainable_paths_of_each_finetune_mode(tmp_path):
  cfg = tiny_cfg(tmp_path)
  assert cfg.finetune.mode == "branch"
  model = nnx.eval_shape(lambda: policy_lib.create(cfg.model, jax.random.key(0)))
  _, tr, fr = trainable.split(model, trainable.predicate(cfg, "finetune"))
  assert _paths(tr) == expected_object_branch_paths()
  assert "denoiser/head/kernel" in _paths(fr) and "vision/pos_embedding" in _paths(fr)
  # Extra layers named by pattern join the trainables, nothing else does.
  cfg2 = config_lib.override(cfg, ["finetune.train_patterns=['^denoiser/head/']"])
  _, tr2, _ = trainable.split(model, trainable.predicate(cfg2, "finetune"))
  assert _paths(tr2) == expected_object_branch_paths() | {
    "denoiser/head/kernel",
    "denoiser/head/bias",
  }
  # branch_denoiser: all but the ViT.
  cfg3 = config_lib.override(cfg, ["finetune.mode=branch_denoiser"])
  _, tr3, fr3 = trainable.split(model, trainable.predicate(cfg3, "finetune"))
  assert _paths(fr3) == {p for p in _paths(tr) | _paths(fr) if p.startswith("vision/")}
  # Full mode (the schema's default): everything.
  cfg4 = config_lib.override(cfg, ["finetune.mode=full"])
  assert config_lib.FinetuneConfig().mode == "full"
  _, tr4, fr4 = trainable.split(model, trainable.predicate(cfg4, "finetune"))
  assert not list(nnx.to_flat_state(fr4)) and len(_paths(tr4)) == len(_paths(tr)) + len(_paths(fr))
  with pytest.raises(ValueError, match="renamed branch"):
    trainable.predicate(config_lib.override(cfg, ["finetune.mode=object_branch"]), "finetune")


def test_object_encoder_trains_at_the_vision_lr(tmp_path):
  cfg = tiny_cfg(tmp_path)
  model = nnx.eval_shape(lambda: policy_lib.create(cfg.model, jax.random.key(0)))
  _, tr, _ = trainable.split(model, trainable.predicate(cfg, "finetune"))
  groups = flat_state(optimizer_lib.labels(tr))
  assert {g for p, g in groups.items() if p.startswith("object_encoder/")} == {"vision"}
  assert groups["denoiser/control_pos"] == "default"


@pytest.fixture(scope="module")
def four_steps(tmp_path_factory, fake_batches):
  """Uninterrupted 4-step object-branch fine-tune (from random init, as the ablation allows), a
  checkpoint every two steps, the raw weights as its policy (train.policy_weights="raw"): (cfg,
  initial state, final state, loss.png's bytes as the batch of step 3 is drawn, i.e. after the
  first checkpoint and while the run still trains)."""
  cfg = tiny_cfg(tmp_path_factory.mktemp("straight"), policy_weights="raw")
  cfg = config_lib.override(cfg, ["finetune.use_pretrained=False", *ONE_LAYER])
  setup = state_lib.build(cfg, "finetune", trainer.sharding.make_mesh(1))
  init = state_lib.init_state(setup, state_lib.init_params(cfg, setup))
  init = jax.device_get(init)
  batches, plot = fake_batches(cfg), pathlib.Path(cfg.train.workdir) / "loss.png"
  mid_run = []

  def watched(start):
    for i, b in enumerate(batches(start)):
      if i == 2:
        mid_run.append(plot.read_bytes() if plot.exists() else None)
      yield b

  final = trainer.train(
    cfg, "finetune", batches=watched, stats=identity_norm_stats(cfg.model), progress=False
  )
  return cfg, init, jax.device_get(final), mid_run[0]


def _bytes(state) -> dict[str, bytes]:
  return {k: np.asarray(v[...]).tobytes() for k, v in flat_state(state).items()}


def test_frozen_bitwise_unchanged_and_trainables_moved(four_steps):
  _, init, final, _ = four_steps
  assert int(final.step) == 4
  assert _bytes(final.frozen) == _bytes(init.frozen)
  before, after = _bytes(init.trainable), _bytes(final.trainable)
  assert set(before) == set(after)
  # Every trainable moved but the empty-mask embedding: the fake batches' only empty mask of a
  # current frame is at step 0, when the zero K_z/V_z pass no gradient to the object tokens.
  assert sorted(k for k in before if before[k] == after[k]) == ["object_encoder/empty_embed"]


def test_optimizer_state_only_for_trainables(four_steps):
  _, _, final, _ = four_steps
  n_train = sum(x.size for x in jax.tree.leaves(final.trainable))
  n_opt = sum(np.size(x) for x in jax.tree.leaves(final.opt_state))
  # AdamW keeps mu and nu per trainable value, plus a few step counters.
  assert 2 * n_train <= n_opt <= 2 * n_train + 16


@pytest.fixture(scope="module")
def stopped_then_resumed(four_steps, tmp_path_factory, fake_batches):
  """The four steps' run again in a new directory, a NaN action in the batch of its third step,
  then resumed with the good batches: (workdir, the error it stopped with, the checkpoint steps
  it left, the state the resume trained to). One stopped run serves both the stop's test and the
  resume's (a stop after the step-2 checkpoint is what any interruption leaves)."""
  cfg4, _, _, _ = four_steps
  workdir = tmp_path_factory.mktemp("stopped")
  cfg = config_lib.override(cfg4, [f"train.workdir={workdir}"])
  good, stats = fake_batches(cfg), identity_norm_stats(cfg.model)

  def poisoned(start):
    for i, b in enumerate(good(start)):
      if start + i == 2:  # the third step sees a NaN action
        b = b.replace(
          actions=np.where(
            np.arange(b.actions.size).reshape(b.actions.shape) == 0, np.nan, b.actions
          ).astype(np.float32)
        )
      yield b

  with pytest.raises(metrics_lib.NonFiniteLossError) as stopped:
    trainer.train(cfg, "finetune", batches=poisoned, stats=stats, progress=False)
  left = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
  resumed = trainer.train(cfg, "finetune", batches=good, stats=stats, progress=False)
  return workdir, stopped.value, left, jax.device_get(resumed)


def test_resume_is_bitwise_identical(four_steps, stopped_then_resumed):
  _, _, straight, _ = four_steps
  workdir, _, _, resumed = stopped_then_resumed
  assert int(resumed.step) == 4
  for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed), strict=True):
    assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
  rows = (workdir / "metrics.jsonl").read_text().splitlines()
  assert [int(re.search(r'"step": (\d+)', r).group(1)) for r in rows] == [1, 2, 3, 4]
  assert (workdir / "loss.png").exists()


def test_loss_png_is_refreshed_at_each_checkpoint(four_steps):
  # Four steps, a checkpoint every two: the curve is on disk once the first checkpoint is, while
  # the run still trains, and drawn again (with all four steps) at the second.
  cfg, _, _, mid_run = four_steps
  png = b"\x89PNG\r\n\x1a\n"
  assert mid_run is not None and mid_run[:8] == png
  final = (pathlib.Path(cfg.train.workdir) / "loss.png").read_bytes()
  assert final[:8] == png and final != mid_run
  assert not list(pathlib.Path(cfg.train.workdir).glob("*.partial"))


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(stopped_then_resumed):
  _, error, left, _ = stopped_then_resumed
  assert isinstance(error, metrics_lib.NonFiniteLossError) and "step 3" in str(error)
  assert left == [2]


def test_policy_weights_raw_saves_the_optimizers_weights(four_steps):
  """train.policy_weights="raw" (the released deployment) puts the raw weights, not the EMA, in
  the policy item that serving and fine-tuning read; the train state keeps both."""
  from controlvla_jax.training import checkpoints

  cfg, _, final, _ = four_steps
  assert cfg.train.policy_weights == "raw"
  _, model, _, step = checkpoints.load_policy(cfg.train.workdir)
  policy = _bytes(nnx.state(model, nnx.Param))
  assert step == 4 and policy == _bytes(state_lib.policy_params(final, use_ema=False))
  assert policy != _bytes(state_lib.policy_params(final, use_ema=True))
