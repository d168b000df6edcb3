"""Structural facts of the released model: the control memory reads the current frame only, and
the decoder's self-attention is not causal (unless switched on)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax.models import config as mc, policy as policy_lib

# The tiny policy with one ViT block on 32 px frames, and a live branch, so masks matter.
TINY_VISION = dataclasses.replace(mc.TINY_VISION, image_size=32, depth=1)
CFG = mc.tiny(vision=TINY_VISION).with_object_branch(zero_init=False)


def test_only_the_current_frames_masks_reach_the_model():
  model = policy_lib.create(CFG, jax.random.key(0))
  graphdef, state = nnx.split(model)
  fn = jax.jit(lambda s, o: nnx.merge(graphdef, s).sample_actions(o, jax.random.key(3)))
  sample = lambda obs: np.asarray(fn(state, jax.tree.map(jnp.asarray, obs)))  # one jit, reused
  obs = CFG.fake_obs(batch_size=2, seed=1)
  masks = obs.object_masks
  base = sample(obs)
  past = masks.copy()
  past[:, :-1] = 1 - past[:, :-1]  # every past mask changed
  np.testing.assert_array_equal(sample(obs.replace(object_masks=past)), base)
  one_frame = masks[:, -1:]  # [B, 1, N, H, W]: what a client may send
  np.testing.assert_array_equal(sample(obs.replace(object_masks=one_frame)), base)
  now = masks.copy()
  now[:, -1] = 1 - now[:, -1]
  assert np.abs(sample(obs.replace(object_masks=now)) - base).max() > 1e-4


def _first_token_grad_wrt_last_action(cfg):
  model = policy_lib.create(cfg, jax.random.key(0))
  obs = jax.tree.map(jnp.asarray, cfg.fake_obs(batch_size=1, seed=2))
  x = jax.random.normal(jax.random.key(1), (1, cfg.action_horizon, cfg.action_dim))

  def eps0(x):
    memory, control = model.encode_observation(obs)
    cache = model.denoiser.encode_memory(memory, control)
    return model.denoiser(x, jnp.array([10]), cache)[0, 0].sum()

  return np.asarray(jax.jit(jax.grad(eps0))(x))[0, -1]  # jitted: op by op takes ten times longer


def test_self_attention_is_not_causal_in_the_paper_and_tiny_configs():
  assert not mc.paper().denoiser.causal_self_attention and not CFG.denoiser.causal_self_attention
  assert np.abs(_first_token_grad_wrt_last_action(CFG)).max() > 0
  causal = CFG.replace(denoiser=dataclasses.replace(CFG.denoiser, causal_self_attention=True))
  assert np.abs(_first_token_grad_wrt_last_action(causal)).max() == 0


def test_proprio_keys_give_one_linear_token_per_key_and_frame():
  cfg = mc.tiny(vision=TINY_VISION, proprio_dim=16, proprio_keys=(3, 6, 6, 1))
  assert cfg.memory_length == 2 * (cfg.vision.num_tokens + 4) + 2
  model = policy_lib.create(cfg, jax.random.key(0))
  obs = jax.tree.map(jnp.asarray, cfg.fake_obs(batch_size=2, seed=4))
  graphdef, state = nnx.split(model)
  memory_shape = jax.eval_shape(lambda s: nnx.merge(graphdef, s).encode_observation(obs)[0], state)
  assert memory_shape.shape == (2, cfg.memory_length - 1, cfg.denoiser.width)
  tokens = model.encode_proprio(obs.proprio)  # key-major: [pos t0, pos t1, rot t0, ...]
  third_key_frame_1 = model.proprio_keys[2](obs.proprio[:, 1, 9:15])
  np.testing.assert_allclose(
    np.asarray(tokens[:, 2 * 2 + 1]), np.asarray(third_key_frame_1), rtol=1e-6
  )
  with pytest.raises(ValueError, match="add up"):
    policy_lib.create(mc.tiny(proprio_dim=10, proprio_keys=(3, 6, 6, 1)), jax.random.key(0))
