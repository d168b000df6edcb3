"""A policy trained on the released (relative) proprio, served: the robot sends absolute poses and
the episode's first pose, the server computes what the pipeline computed."""

import dataclasses

import jax
import numpy as np
import pytest

from controlvla_jax.data import actions
from controlvla_jax.models import config as mc, policy as policy_lib
from controlvla_jax.serving import policy as serving_policy
from controlvla_jax.serving.validate import ObservationError


@pytest.fixture(scope="module")
def relative_policy():
  cfg = mc.tiny(proprio_dim=16, proprio_keys=(3, 6, 6, 1))
  stats = serving_policy.identity_norm_stats(mc.tiny())
  stats = dataclasses.replace(
    stats,
    proprio=dataclasses.replace(
      stats.proprio,
      **{
        k: np.resize(getattr(stats.proprio, k), 16)
        for k in ("mean", "std", "q01", "q99", "min", "max")
      },
    ),
  )
  return serving_policy.ServingPolicy(
    cfg,
    policy_lib.create(cfg, jax.random.key(0)),
    stats,
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
    proprio="relative",
  )


def _pose(x, yaw):
  R = actions.euler_xyz_to_matrix(np.array([np.pi, 0.0, yaw]))
  return np.concatenate([[x, 0.1, 0.3], actions.matrix_to_rot6d(R), [0.5]]).astype(np.float32)


def test_server_computes_the_pipelines_relative_proprio(relative_policy):
  frames = np.stack([_pose(0.40, 0.1), _pose(0.42, 0.2)])
  start = _pose(0.3, 0.0)
  obs = {
    "image": np.zeros((2, 64, 64, 3), np.uint8),
    "proprio": frames,
    "proprio_start": start,
    "instruction": "x",
  }
  assert relative_policy.metadata["proprio"] == "relative"
  assert relative_policy.metadata["proprio_dim"] == 10  # robots send absolute poses
  prepared = relative_policy.prepare(obs)
  want = actions.relative_proprio(frames, start)
  np.testing.assert_allclose(prepared.proprio, want, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(prepared.proprio[-1, :9], [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-6)
  relative_policy.infer(prepared, seed=0)


def test_relative_proprio_needs_the_episode_start(relative_policy):
  obs = {
    "image": np.zeros((2, 64, 64, 3), np.uint8),
    "instruction": "x",
    "proprio": np.stack([_pose(0.4, 0.1)] * 2),
  }
  with pytest.raises(ObservationError, match="proprio_start"):
    relative_policy.prepare(obs)
