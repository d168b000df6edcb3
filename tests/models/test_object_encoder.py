import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax.models import object_encoder as oe
from controlvla_jax.models.config import ObjectEncoderConfig


def test_geometry_follows_the_released_box_rules():
  m = np.zeros((4, 20, 30), np.uint8)
  m[0, 4:10, 6:16] = 1  # rows 4..9, cols 6..15
  m[2, 7, 0:5] = 1  # one row: widened to rows 6..7, [6, 8)
  m[3, 19, 29] = 1  # one pixel in the corner: [18, 20) x [28, 30)
  centroid, box, empty = oe.mask_geometry(jnp.asarray(m))
  np.testing.assert_array_equal(np.asarray(centroid[0]), [6, 10])  # 6.5, 10.5 truncated
  np.testing.assert_array_equal(np.asarray(box[0]), [4, 6, 9, 15])  # the last row/col left out
  np.testing.assert_array_equal(np.asarray(box[1]), [0, 0, 1, 1])  # empty: the corner pixel
  np.testing.assert_array_equal(np.asarray(box[2]), [6, 0, 8, 4])
  np.testing.assert_array_equal(np.asarray(box[3]), [18, 28, 20, 30])
  assert np.asarray(empty).tolist() == [False, True, False, False]


def test_crop_resize_is_bilinear_with_half_pixel_centres():
  m = np.zeros((24, 24), np.uint8)
  m[3:9, 10:22] = 1
  _, box, _ = oe.mask_geometry(jnp.asarray(m)[None])
  crop = oe.crop_resize(jnp.asarray(m), box[0], 8)
  assert crop.shape == (8, 8)
  np.testing.assert_allclose(np.asarray(crop), 1.0)  # the crop lies inside the mask
  # A 2x2 checker upsampled to 4x4: the torch align_corners=False weights (0.25 / 0.75, edges clamped).
  checker = jnp.asarray([[1.0, 0.0], [0.0, 1.0]])
  up = oe.crop_resize(checker, jnp.asarray([0, 0, 2, 2]), 4)
  np.testing.assert_allclose(np.asarray(up[0]), [1.0, 0.75, 0.25, 0.0], atol=1e-6)
  np.testing.assert_allclose(np.asarray(up[1]), [0.75, 0.625, 0.375, 0.25], atol=1e-6)


def test_sine_table_interleaves_sin_and_cos():
  t = oe.sine_2d(jnp.asarray([3]), jnp.asarray([5]), 8)[0]
  f = np.exp(np.arange(0, 4, 2) * -(np.log(1e4) / 4))
  expect = [
    np.sin(3 * f[0]),
    np.cos(3 * f[0]),
    np.sin(3 * f[1]),
    np.cos(3 * f[1]),
    np.sin(5 * f[0]),
    np.cos(5 * f[0]),
    np.sin(5 * f[1]),
    np.cos(5 * f[1]),
  ]
  np.testing.assert_allclose(np.asarray(t), expect, rtol=1e-6)


@pytest.fixture(scope="module")
def encoder():
  return oe.ObjectEncoder(ObjectEncoderConfig(num_objects=2), 16, rngs=nnx.Rngs(params=0))


def test_tokens_empty_embedding_and_per_object_weights(encoder):
  enc = encoder
  masks = np.zeros((2, 2, 16, 16), np.uint8)
  masks[0, 0, 2:6, 3:9] = 1
  masks[1, 1, 8:15, 1:4] = 1  # sample 0 object 1 and sample 1 object 0 stay empty
  tokens = enc(jnp.asarray(masks)).reshape(2, 2, 2, 16)  # B, N, (pos, shape), D
  np.testing.assert_allclose(tokens[0, 1, 0], enc.empty_embed[...][1], rtol=1e-6)
  np.testing.assert_allclose(tokens[1, 0, 0], enc.empty_embed[...][0], rtol=1e-6)
  # Same mask in the other object slot: another object's embedding and its own CNN.
  swapped = jnp.asarray(masks[:, ::-1].copy())
  t2 = enc(swapped).reshape(2, 2, 2, 16)
  delta = enc.object_embed[...][1] - enc.object_embed[...][0]
  np.testing.assert_allclose(t2[0, 1, 0] - tokens[0, 0, 0], delta, atol=1e-5)
  assert float(jnp.abs(t2[0, 1, 1] - tokens[0, 0, 1]).max()) > 1e-4
  # Batched call == one call per sample.
  single = jnp.concatenate([enc(jnp.asarray(masks[i : i + 1])) for i in range(2)])
  np.testing.assert_allclose(np.asarray(single), np.asarray(enc(jnp.asarray(masks))), atol=1e-5)


def test_shape_cnn_uses_no_batch_statistics(encoder):
  """GroupNorm: a mask's shape token does not depend on the other masks of the batch."""
  masks = np.zeros((3, 2, 16, 16), np.uint8)
  masks[0, :, 1:7, 2:12] = 1
  masks[1, :, 4:16, 0:5] = 1
  masks[2, :, 9:11, 9:15] = 1
  alone = encoder(jnp.asarray(masks[:1]))
  together = encoder(jnp.asarray(masks))[:1]
  np.testing.assert_allclose(np.asarray(alone), np.asarray(together), atol=1e-5)
  assert isinstance(encoder.shape_cnns[0].norm1, nnx.GroupNorm)
