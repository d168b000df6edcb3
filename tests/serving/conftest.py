"""A tiny object-branch policy compiled once per session, and servers on free loopback ports."""

import jax
import numpy as np
import pytest

from controlvla_jax.models import config as mc, policy as policy_lib
from controlvla_jax.serving import policy as serving_policy, server as serving_server

MAX_MESSAGE_BYTES = 256 * 1024  # small, so the size limits are cheap to test


@pytest.fixture(scope="session")
def cfg():
  return mc.tiny().with_object_branch()


@pytest.fixture(scope="session")
def policy(cfg):
  p = serving_policy.ServingPolicy(
    cfg,
    policy_lib.create(cfg, jax.random.key(0)),
    serving_policy.identity_norm_stats(cfg),
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
  )
  p.warmup()
  return p


@pytest.fixture(scope="session")
def start_server(policy):
  """Starts more servers of the session's policy (stopped at the end of the session)."""
  running = []

  def start(wrapped=None, **kw):
    running.append(_start(wrapped or policy, **kw))
    return running[-1]

  yield start
  for r in running:
    r.stop()


def _start(policy, **kw) -> serving_server.ServerThread:
  config = serving_server.ServerConfig(**{"port": 0, "max_message_bytes": MAX_MESSAGE_BYTES, **kw})
  return serving_server.ServerThread(serving_server.PolicyServer(policy, config))


@pytest.fixture(scope="session")
def server(policy):
  running = _start(policy)
  yield running
  running.stop()


@pytest.fixture(scope="session")
def make_obs(cfg):
  return lambda seed=0, size=None: make_observation(cfg, seed, size)


def make_observation(cfg, seed: int = 0, size: tuple[int, int] | None = None) -> dict:
  """A wire-level observation: uint8 [T_o, H, W, 3], float32 [T_o, D_p], masks [T_o, N, H, W]."""
  r = np.random.default_rng(seed)
  h, w = size or (cfg.vision.image_size,) * 2
  t = cfg.obs_horizon
  obs = {
    "image": r.integers(0, 256, (t, h, w, 3), dtype=np.uint8),
    "proprio": r.standard_normal((t, cfg.proprio_dim)).astype(np.float32),
    "instruction": "put the cube in the bowl",
  }
  if cfg.object_branch:
    masks = np.zeros((t, cfg.objects.num_objects, h, w), np.uint8)
    masks[:, 0, h // 4 : h // 2, w // 4 : w // 2] = 1
    masks[:, 1, h // 2 :, w // 2 :] = 1
    obs["object_masks"] = masks
  return obs


@pytest.fixture(scope="session")
def make_policy(cfg):
  """kwargs -> a ServingPolicy of the session policy's weights (compiled when first used)."""
  return lambda **kw: serving_policy.ServingPolicy(
    cfg,
    policy_lib.create(cfg, jax.random.key(0)),
    serving_policy.identity_norm_stats(cfg),
    serving_policy.hash_embedder(cfg.text_dim),
    crop_scale=0.95,
    **kw,
  )


@pytest.fixture(scope="session")
def batched_policy(make_policy):
  """The session policy's weights served with batch sizes 1, 2 and 4 (compiled when first used)."""
  return make_policy(batch_sizes=(1, 2, 4))
