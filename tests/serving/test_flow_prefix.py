"""A flow-head policy served with `action_prefix` (the same request fields as for diffusion):
hard keeps it (1e-4 after unnormalization), soft pulls the overlap toward it."""

import dataclasses

import jax
import numpy as np
import pytest

from controlvla_jax.models import config as mc, policy as policy_lib
from controlvla_jax.serving import policy as serving_policy, prefix as prefix_lib

D = 6  # prefix length


@pytest.fixture(scope="module")
def flow_policy():
  cfg = mc.tiny(head="flow").with_object_branch()
  stats = serving_policy.identity_norm_stats(cfg)
  # statistics that are not the identity, so the prefix goes through normalization and back
  stats = dataclasses.replace(
    stats,
    actions=dataclasses.replace(
      stats.actions, min=np.full(cfg.action_dim, -0.5), max=np.full(cfg.action_dim, 3.0)
    ),
  )
  return serving_policy.ServingPolicy(
    cfg,
    policy_lib.create(cfg, jax.random.key(0)),
    stats,
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
  )


def _served(policy, obs, seed, spec=None):
  return policy.infer(policy.prepare(obs, spec), seed)[0]


def _prefix(cfg, d: int) -> np.ndarray:
  t = np.linspace(0.0, 1.0, d)[:, None]
  return (1.2 + 0.5 * np.sin(3 * t + np.arange(cfg.action_dim))).astype(np.float32)


def test_flow_hard_prefix_is_kept_within_1e_4(flow_policy, make_obs):
  # make_obs is the session policy's (tiny with the branch): the same shapes as this one
  want = _prefix(flow_policy.cfg, D)
  actions = _served(flow_policy, make_obs(), 4, prefix_lib.PrefixRequest(want, "hard", D))
  np.testing.assert_allclose(actions[:D], want, atol=1e-4, rtol=0)
  assert np.abs(_served(flow_policy, make_obs(), 4)[:D] - want).max() > 0.1  # not its own choice
  meta = flow_policy.metadata  # the server names the head and its step count
  assert (meta["action_head"], meta["sampling_steps"]) == ("flow", flow_policy.cfg.flow.euler_steps)


def test_flow_soft_prefix_pulls_the_overlap(flow_policy, make_obs):
  want = _prefix(flow_policy.cfg, 10)
  for seed in (1, 2):
    free = _served(flow_policy, make_obs(), seed)
    soft = _served(flow_policy, make_obs(), seed, prefix_lib.PrefixRequest(want, "soft", 4))
    assert np.isfinite(soft).all()
    assert np.abs(soft[:10] - want).mean() < 0.5 * np.abs(free[:10] - want).mean()
