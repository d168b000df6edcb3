"""Seeds as a batch dimension: a member of an ensemble is the run its seed trains alone."""

import json

import jax
import numpy as np

from controlvla_jax import config as config_lib
from controlvla_jax.nnx_utils import flat_state
from controlvla_jax.serving.policy import identity_norm_stats
from controlvla_jax.training import ensemble, trainer


def _cfg(workdir, **train):
  overrides = [
    f"train.workdir={workdir}",
    "train.steps=3",
    "train.log_every=1",
    "train.checkpoint_every=3",
    "data.batch_size=2",
    "optim.warmup_steps=1",
    "finetune.use_pretrained=False",
    "finetune.mode=full",
    # One layer of each: a member is its seed's run at any depth, at about half the compile.
    "model.vision.depth=1",
    "model.denoiser.depth=1",
  ]
  return config_lib.get("tiny_finetune", overrides + [f"train.{k}={v}" for k, v in train.items()])


def _losses(workdir):
  lines = (workdir / "metrics.jsonl").read_text().splitlines()
  return [json.loads(line)["loss"] for line in lines]


def test_ensemble_member_matches_the_seed_trained_alone(tmp_path, fake_batches):
  cfg = _cfg(tmp_path / "cell", seed=5, ensemble=2)
  members = ensemble.members(cfg)
  assert [m.train.seed for m in members] == [5, 6]
  assert [m.data.seed for m in members] == [cfg.data.seed, cfg.data.seed + 1]
  stats = identity_norm_stats(cfg.model)
  together = ensemble.train(
    members, "finetune", batches=[fake_batches(m) for m in members], stats=stats, progress=False
  )
  alone_cfg = config_lib.override(members[1], [f"train.workdir={tmp_path / 'alone'}"])
  alone = trainer.train(
    alone_cfg, "finetune", batches=fake_batches(alone_cfg), stats=stats, progress=False
  )
  for part in ("trainable", "ema"):
    got, want = flat_state(getattr(together[1], part)), flat_state(getattr(alone, part))
    assert got.keys() == want.keys()
    for k in want:
      np.testing.assert_allclose(got[k][...], want[k][...], rtol=2e-5, atol=2e-6, err_msg=k)
  np.testing.assert_allclose(
    _losses(tmp_path / "cell_s6"), _losses(tmp_path / "alone"), rtol=1e-5, atol=1e-6
  )
  # The members are independent runs: another seed, other parameters.
  k = "denoiser/head/kernel"
  a, b = flat_state(together[0].trainable)[k][...], flat_state(together[1].trainable)[k][...]
  assert not np.allclose(a, b)
  # Each member's run directory is an ordinary run's: its config has ensemble 1, its checkpoint
  # restores as the state it trained to.
  for m, state in zip(members, together, strict=True):
    run_cfg, _ = trainer.checkpoints.read_run_config(m.train.workdir)
    assert run_cfg.train.ensemble == 1 and run_cfg.train.seed == m.train.seed
    assert int(jax.device_get(state.step)) == 3


def test_every_seed_of_a_run_is_one_compiled_step_as_alone_or_in_an_ensemble(tmp_path):
  """The seed is an argument of the guarded step, no constant of it: the seeds of a cell share
  one compile and one persistent-cache entry (a constant seed compiled once per seed)."""
  from controlvla_jax.training import divergence, sharding, state as state_lib

  def program(seed):
    cfg = _cfg(tmp_path / f"s{seed}", seed=seed)
    setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
    state = state_lib.abstract_state(cfg, setup)
    batch = jax.tree.map(jax.numpy.asarray, cfg.model.fake_batch(cfg.data.batch_size))
    lowered = divergence.jit_guarded_step(cfg, setup).lower(
      state, batch, divergence.healthy(), np.int32(seed)
    )
    return lowered.as_text()

  assert program(5) == program(6)
