"""A policy trained with per-step action statistics (data.action_stats="per_step"), served: the
server unnormalizes position k of every chunk with position k's range, prefixes included."""

import dataclasses

import jax
import numpy as np
import pytest

from controlvla_jax.models import policy as policy_lib
from controlvla_jax.serving import policy as serving_policy, prefix as prefix_lib


def _per_step(stats, horizon: int):
  """Identity statistics made per-step: position k spans [-(k + 1), k + 1] around k / 10."""
  a = stats.actions
  d = len(a.mean)
  k = np.arange(horizon, dtype=np.float64)[:, None]
  half, mid = np.broadcast_to(k + 1, (horizon, d)), np.broadcast_to(k / 10, (horizon, d))
  per_step = dataclasses.replace(
    a,
    mean=np.broadcast_to(a.mean, (horizon, d)).copy(),
    std=np.broadcast_to(a.std, (horizon, d)).copy(),
    q01=mid - half,
    q99=mid + half,
    min=mid - half,
    max=mid + half,
  )
  return dataclasses.replace(stats, actions=per_step), half, mid


def test_served_chunks_use_each_positions_range(cfg, policy, make_obs):
  stats, half, mid = _per_step(policy.norm_stats, cfg.action_horizon)
  keep = stats._rotation_dims(cfg.action_dim)
  served = serving_policy.ServingPolicy(
    cfg,
    policy_lib.create(cfg, jax.random.key(0)),
    stats,
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
  )
  obs = make_obs(3)
  raw, _ = policy.infer(policy.prepare(obs), seed=5)  # identity statistics: the model's output
  got, _ = served.infer(served.prepare(obs), seed=5)
  expected = np.where(keep, raw, raw * half + mid)
  np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
  # A prefix of d actions is normalized with the first d positions' ranges.
  d = 3
  prefix = prefix_lib.PrefixRequest(np.asarray(expected[:d], np.float32), "hard", d)
  prepared = served.prepare(obs, prefix)
  np.testing.assert_allclose(prepared.prefix.actions[:d], np.asarray(raw[:d]), rtol=1e-5, atol=1e-5)


def test_statistics_of_another_shape_are_refused(cfg, policy):
  stats, *_ = _per_step(policy.norm_stats, cfg.action_horizon + 1)
  with pytest.raises(ValueError, match="actions statistics have shape"):
    serving_policy.ServingPolicy(
      cfg,
      policy_lib.create(cfg, jax.random.key(0)),
      stats,
      serving_policy.hash_embedder(cfg.text_dim),
      crop_scale=0.95,
    )
