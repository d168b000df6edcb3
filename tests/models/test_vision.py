"""The CLIP ViT encoder: shapes (tiny allocated, paper abstract), parameter count, input handling."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax.models import vision
from controlvla_jax.models.config import TINY_VISION, VisionConfig

VIT_B16_PARAMS = 85_799_424  # CLIP ViT-B/16 image tower without its final `proj` (768 x 512)


def _count(state) -> int:
  return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state))


def test_tiny_encoder_keeps_leading_dims_and_is_finite():
  graphdef, state = nnx.split(vision.VisionEncoder(TINY_VISION, rngs=nnx.Rngs(0)))
  encode = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x))
  s = TINY_VISION.image_size
  images = np.random.default_rng(0).integers(0, 256, (2, 3, s, s, 3), dtype=np.uint8)
  tokens = encode(state, images)
  assert tokens.shape == (2, 3, TINY_VISION.num_tokens, TINY_VISION.width)
  assert tokens.dtype == jnp.float32
  assert np.isfinite(np.asarray(tokens)).all()
  # Each frame is encoded on its own: frame (1, 2) alone gives the same tokens.
  alone = encode(state, images[1, 2])
  np.testing.assert_allclose(np.asarray(alone), np.asarray(tokens[1, 2]), atol=1e-5)


def test_ln_post_normalizes_every_token():
  enc = vision.VisionEncoder(TINY_VISION, rngs=nnx.Rngs(1))
  s = TINY_VISION.image_size
  tokens = np.asarray(enc(jnp.full((1, s, s, 3), 200, jnp.uint8)))
  np.testing.assert_allclose(tokens.mean(-1), 0.0, atol=1e-4)
  np.testing.assert_allclose(tokens.std(-1), 1.0, atol=1e-2)


def test_pixel_norm_unit_as_released_or_clip_statistics():
  pixel = jnp.asarray(np.array([[[[255, 0, 128]]]], np.uint8))
  assert VisionConfig().pixel_norm == "unit"  # the released encoder feeds x / 255 to its ViT
  unit = vision.VisionEncoder(TINY_VISION, rngs=nnx.Rngs(0))
  np.testing.assert_allclose(
    np.asarray(unit.normalize(pixel))[0, 0, 0], [1.0, 0.0, 128 / 255], rtol=1e-6
  )
  clip = vision.VisionEncoder(dataclasses.replace(TINY_VISION, pixel_norm="clip"), rngs=nnx.Rngs(0))
  got = np.asarray(clip.normalize(pixel))[0, 0, 0]
  want = (np.array([1.0, 0.0, 128 / 255]) - np.array(vision.CLIP_MEAN)) / np.array(vision.CLIP_STD)
  np.testing.assert_allclose(got, want, rtol=1e-6)


def test_init_is_normal_002_and_layernorm_ones_zeros():
  enc = vision.VisionEncoder(
    VisionConfig(image_size=32, width=64, depth=1, num_heads=2), rngs=nnx.Rngs(0)
  )
  assert 0.015 < float(jnp.std(enc.pos_embedding[...])) < 0.025
  assert 0.015 < float(jnp.std(enc.patch_embed.kernel[...])) < 0.025
  assert enc.patch_embed.bias is None  # CLIP's conv1 has no bias
  np.testing.assert_array_equal(enc.ln_pre.scale[...], 1.0)
  np.testing.assert_array_equal(enc.blocks[0].ln_2.bias[...], 0.0)
  np.testing.assert_array_equal(enc.blocks[0].attn.query.bias[...], 0.0)


def test_paper_encoder_is_vit_b16_abstractly():
  cfg = VisionConfig()
  enc = nnx.eval_shape(lambda: vision.VisionEncoder(cfg, rngs=nnx.Rngs(0)))
  state = nnx.state(enc, nnx.Param)
  assert _count(state) == VIT_B16_PARAMS
  assert state["patch_embed"]["kernel"].shape == (16, 16, 3, 768)
  assert state["pos_embedding"].shape == (197, 768)
  assert state["blocks"][11]["attn"]["query"]["kernel"].shape == (768, 12, 64)
  assert state["blocks"][11]["attn"]["out"]["kernel"].shape == (12, 64, 768)
  assert state["blocks"][11]["mlp"]["fc1"]["kernel"].shape == (768, 3072)
  graphdef, params = nnx.split(enc)
  images = jax.ShapeDtypeStruct((2, 2, 224, 224, 3), jnp.uint8)
  out = jax.eval_shape(lambda p, x: nnx.merge(graphdef, p)(x), params, images)
  assert out.shape == (2, 2, 197, 768) and out.dtype == jnp.float32


def test_wrong_image_size_is_an_error():
  enc = vision.VisionEncoder(TINY_VISION, rngs=nnx.Rngs(0))
  with pytest.raises(ValueError, match="expected images"):
    enc(jnp.zeros((1, 32, 32, 3), jnp.uint8))


def test_mlp_activation_switch():
  x = jax.random.normal(jax.random.key(0), (3, 8))
  for quick, act in (
    (True, vision.quick_gelu),
    (False, lambda h: jax.nn.gelu(h, approximate=False)),
  ):
    mlp = vision.MLP(8, 32, quick, rngs=nnx.Rngs(0))
    np.testing.assert_allclose(np.asarray(mlp(x)), np.asarray(mlp.fc2(act(mlp.fc1(x)))), atol=1e-6)
  np.testing.assert_allclose(
    float(vision.quick_gelu(jnp.float32(1.0))), 1 / (1 + np.exp(-1.702)), rtol=1e-6
  )
