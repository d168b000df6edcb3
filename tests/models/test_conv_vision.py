"""The conv encoder of the simulation policy: its token grid, and the spatial-softmax keypoints."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax.errors import UserError
from controlvla_jax.models import conv_vision, policy as policy_lib
from controlvla_jax.models.config import SIM_VISION, VisionConfig

SMALL = dataclasses.replace(SIM_VISION, image_size=32, width=32, conv_channels=(8, 16))  # 4 x 4


def _image(seed: int = 0) -> np.ndarray:
  return np.random.default_rng(seed).integers(0, 256, (2, 3, 32, 32, 3), dtype=np.uint8)


def _encode(enc: conv_vision.ConvEncoder, image: np.ndarray) -> jax.Array:
  """The encoder's tokens, jitted (op by op, every convolution would compile on its own)."""
  graphdef, state = nnx.split(enc)
  return jax.jit(lambda s, x: nnx.merge(graphdef, s)(x))(state, jnp.asarray(image))


def test_grid_tokens_keep_leading_dims():
  enc = conv_vision.ConvEncoder(SMALL, rngs=nnx.Rngs(0))
  out = _encode(enc, _image())
  assert SMALL.num_tokens == 16
  assert out.shape == (2, 3, 16, 32) and bool(jnp.isfinite(out).all())


def test_keypoints_add_one_token():
  cfg = dataclasses.replace(SMALL, keypoints=8)
  enc = conv_vision.ConvEncoder(cfg, rngs=nnx.Rngs(0))
  out = _encode(enc, _image())
  assert cfg.num_tokens == 17 and out.shape == (2, 3, 17, 32)
  # the grid tokens are those of the same encoder without keypoints (same seed, same parameters)
  plain = _encode(conv_vision.ConvEncoder(SMALL, rngs=nnx.Rngs(0)), _image())
  np.testing.assert_array_equal(np.asarray(out[..., :16, :]), np.asarray(plain))


def test_spatial_softmax_finds_a_peak_and_follows_it():
  cfg = dataclasses.replace(SMALL, keypoints=1)
  enc = conv_vision.ConvEncoder(cfg, rngs=nnx.Rngs(0))
  enc.keypoint_maps.kernel[...] = jnp.zeros((16, 1)).at[0, 0].set(50.0)
  enc.keypoint_maps.bias[...] = jnp.zeros((1,))
  axis = np.linspace(-1.0, 1.0, 4)
  for row, col in [(0, 0), (2, 1), (3, 3)]:
    fmap = jnp.zeros((1, 4, 4, 16)).at[0, row, col, 0].set(1.0)
    xy = np.asarray(enc.keypoints(fmap))[0, 0]
    np.testing.assert_allclose(xy, [axis[col], axis[row]], atol=1e-6)


def test_keypoints_from_the_finer_map():
  cfg = dataclasses.replace(SMALL, keypoints=1, keypoint_level=0)  # the patchify's 8 x 8 map
  enc = conv_vision.ConvEncoder(cfg, rngs=nnx.Rngs(0))
  assert enc.keypoint_maps.kernel.shape == (8, 1)
  enc.keypoint_maps.kernel[...] = jnp.zeros((8, 1)).at[3, 0].set(50.0)
  enc.keypoint_maps.bias[...] = jnp.zeros((1,))
  fmap = jnp.zeros((1, 8, 8, 8)).at[0, 6, 1, 3].set(1.0)
  axis = np.linspace(-1.0, 1.0, 8)
  np.testing.assert_allclose(np.asarray(enc.keypoints(fmap))[0, 0], [axis[1], axis[6]], atol=1e-6)
  assert _encode(enc, _image()).shape == (2, 3, 17, 32)


def test_keypoints_only_for_the_conv_encoder():
  with pytest.raises(UserError, match="keypoints"):
    VisionConfig(kind="vit", keypoints=4)
  with pytest.raises(UserError, match="keypoints"):
    dataclasses.replace(SMALL, keypoints=-1)
  with pytest.raises(UserError, match="keypoints"):
    dataclasses.replace(SMALL, keypoints=4, keypoint_level=2)


def test_keypoint_policy_builds_and_its_loss_is_finite():
  from controlvla_jax.models import config as mc

  # the sim policy with a one-layer, 32-wide decoder: the keypoint token's path, faster built
  denoiser = dataclasses.replace(mc.SIM_DENOISER, width=32, depth=1)
  cfg = mc.sim(vision=dataclasses.replace(SMALL, keypoints=4), denoiser=denoiser)
  graphdef, state = nnx.split(policy_lib.create(cfg, jax.random.key(0)))
  # jitted: op by op, the sim model's convolutions take far longer than their compile
  loss = jax.jit(lambda s, b: nnx.merge(graphdef, s).compute_loss(b, jax.random.key(1)))(
    state, cfg.fake_batch(2)
  )
  loss = loss[0] if isinstance(loss, tuple) else loss
  assert cfg.memory_length == 2 * (17 + 1) + 2
  assert bool(jnp.isfinite(loss))
