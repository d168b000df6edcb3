"""`controlvla serve --checkpoint` (`from_run`): a run directory the training code wrote, served."""

import dataclasses

import jax
import numpy as np
from flax import nnx

from controlvla_jax import config as config_lib
from controlvla_jax.models import config as mc, policy as policy_lib
from controlvla_jax.serving import policy as serving_policy
from controlvla_jax.training import checkpoints


def test_a_saved_run_is_served_with_its_weights_stats_and_text_encoder(tmp_path, cfg):
  assert cfg == mc.tiny().with_object_branch()  # the session's config: its compilation is cached
  exp = config_lib.ExperimentConfig(model=cfg, task="put the cube in the bowl")
  exp = dataclasses.replace(exp, data=dataclasses.replace(exp.data, serve_jpeg_quality=90))
  model = policy_lib.create(exp.model, jax.random.key(3))
  stats = serving_policy.identity_norm_stats(exp.model)
  # Positions and gripper mapped to [0, 10], so the reply shows that the run's statistics were
  # applied (rotation entries pass through the released normalizer).
  stats = dataclasses.replace(
    stats, actions=dataclasses.replace(stats.actions, min=np.zeros(10), max=np.full(10, 10.0))
  )
  checkpoints.write_run_metadata(tmp_path, exp, "pretrain", stats)
  mngr = checkpoints.manager(tmp_path)
  checkpoints.save(mngr, 7, {"step": np.zeros(())}, nnx.state(model))
  mngr.wait_until_finished()
  mngr.close()

  policy, task = serving_policy.from_run(str(tmp_path))
  assert task == exp.task and policy.metadata["model"] == "tiny@7"
  assert policy.metadata["jpeg_quality"] == 90  # the run's own codec setting
  assert serving_policy.from_run(str(tmp_path), jpeg_quality=0)[0].metadata["jpeg_quality"] == 0
  saved = jax.tree.leaves(nnx.state(model))  # load_policy builds from key(0): these must win
  for a, b in zip(jax.tree.leaves(policy.state), saved, strict=True):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  fake = exp.model.fake_obs()
  prepared = policy.prepare(
    {
      "image": fake.image[0],
      "proprio": fake.proprio[0],
      "object_masks": fake.object_masks[0],
      "instruction": exp.task,
    }
  )
  actions, _ = policy.infer(prepared, seed=0)
  scaled = actions[:, [0, 1, 2, 9]]
  assert actions.shape == (16, 10) and 0 <= scaled.min() and scaled.max() <= 10
  assert scaled.max() > 1.5  # unnormalized by the run's statistics, not left in [-1, 1]
  assert np.abs(actions[:, 3:9]).max() <= 1.0  # rotations as the model gave them
