"""The on-device augmentation against the host's (data/frames.py): the same parameters give the
same frames (to one level) and the same masks, and the device draws the same distribution."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from controlvla_jax.data import augment_jax, frames, packing

H, W, S = 90, 160, 48  # a DROID-like aspect ratio, frames squeezed to S x S as the host does
JITTER, CROP, ROT = (0.3, 0.4, 0.5, 0.08), 0.95, 5.0


def _scene(r, k):
  y, x = np.mgrid[0:H, 0:W].astype(np.float32)
  img = np.stack([128 + 60 * np.sin(x / 9 + k) * np.cos(y / 13), x * 1.5, 100 + y], -1)
  return np.clip(img + r.normal(0, 8, (H, W, 3)), 0, 255).astype(np.uint8)


def _masks(mask_hw):
  h, w = mask_hw
  m = np.zeros((2, 2, h, w), np.uint8)  # [T, N, h, w]
  m[:, 0, h // 5 : h // 2, w // 6 : w // 2] = 1
  m[1, 1, 2 * h // 3 : h - 3, 3 : w // 4] = 1  # only in the second frame
  return m


def _host(raw_TxHxWx3, masks, p):
  return frames.transform(list(raw_TxHxWx3), masks, S, p)


def _device(raw_BxTxHxWx3, masks_BxTxNxhxw, params):
  resized = np.stack(
    [[cv2.resize(f, (S, S), interpolation=cv2.INTER_AREA) for f in w] for w in raw_BxTxHxWx3]
  )
  packed = packing.pack_masks(masks_BxTxNxhxw)
  fn = jax.jit(lambda im, bits, p: augment_jax.transform(im, bits, packed["width"], p))
  image, masks = fn(jnp.asarray(resized), jnp.asarray(packed["bits"]), params)
  return np.asarray(image), np.asarray(masks)


@pytest.mark.parametrize("mask_hw", [(H, W), (H // 2, W // 2)])
def test_same_parameters_same_frames_and_masks(mask_hw):
  r = np.random.default_rng(0)
  raw = np.stack([[_scene(r, 2 * b), _scene(r, 2 * b + 1)] for b in range(6)])
  masks = np.stack([_masks(mask_hw)] * 6)
  params = [frames.sample_params(r, CROP, ROT, JITTER) for _ in range(5)] + [
    frames.eval_params(CROP)
  ]
  image, out_masks = _device(raw, masks, augment_jax.from_host(params))
  for b, p in enumerate(params):
    want_image, want_masks = _host(raw[b], masks[b], p)
    diff = np.abs(image[b].astype(int) - want_image)
    assert diff.max() <= 1 and diff.mean() < 0.2, (b, diff.max(), diff.mean())
    # the same geometry on the masks: nearest-neighbour from their own resolution
    assert (out_masks[b] == want_masks).mean() >= 0.999, (b, (out_masks[b] != want_masks).sum())
    assert want_masks.sum() > 0


def _ks(a, b):
  """Two-sample Kolmogorov-Smirnov statistic."""
  grid = np.sort(np.concatenate([a, b]))
  cdf = lambda x: np.searchsorted(np.sort(x), grid, side="right") / len(x)
  return np.abs(cdf(a) - cdf(b)).max()


def test_device_draws_the_host_distribution():
  n = 4000
  host = [frames.sample_params(np.random.default_rng(i), CROP, ROT, JITTER) for i in range(n)]
  keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(n))
  device = jax.device_get(augment_jax.sample_params(keys, CROP, ROT, JITTER))
  b, c, s, h = JITTER
  ranges = {
    "crop_x": (0, 1 - CROP),
    "crop_y": (0, 1 - CROP),
    "angle_deg": (-ROT, ROT),
    "brightness": (1 - b, 1 + b),
    "contrast": (1 - c, 1 + c),
    "saturation": (1 - s, 1 + s),
    "hue": (-h, h),
  }
  for field, (lo, hi) in ranges.items():
    d = np.asarray(getattr(device, field), np.float64)
    x = np.asarray([getattr(p, field) for p in host])
    assert lo <= d.min() and d.max() <= hi, field
    assert abs(d.mean() - x.mean()) < 4 * x.std() / np.sqrt(n), field
    assert abs(d.std() / x.std() - 1) < 0.05, field
    assert _ks(d, x) < 0.04, field  # ~ the 1% critical value at n = 4000
  assert np.all(np.asarray(device.crop_scale) == CROP)
  # and independent across fields (the host draws each separately)
  corr = np.corrcoef(np.stack([np.asarray(getattr(device, f)) for f in ranges]))
  assert np.abs(corr - np.eye(len(ranges))).max() < 0.06


def test_augmented_frames_have_the_host_statistics():
  """Each window of one scene augmented by host draws and by device draws: the per-window
  brightness, colour spread and mask coverage come out distributed alike."""
  r = np.random.default_rng(1)
  n = 256
  raw = np.stack([[_scene(r, 0), _scene(r, 1)]] * n)
  masks = np.stack([_masks((H, W))] * n)
  host = [
    _host(raw[0], masks[0], frames.sample_params(np.random.default_rng(100 + i), CROP, ROT, JITTER))
    for i in range(n)
  ]
  keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(3), i))(jnp.arange(n))
  image, out_masks = _device(raw, masks, augment_jax.sample_params(keys, CROP, ROT, JITTER))
  stats = lambda im, m: (
    im.mean((1, 2, 3, 4)).astype(np.float64),  # brightness per window
    im.reshape(len(im), -1, 3).std(1).mean(1),  # contrast / saturation
    m.mean((1, 2, 3, 4)),
  )  # mask coverage (geometry only)
  host_stats = stats(np.stack([i for i, _ in host]), np.stack([m for _, m in host]))
  for name, d, x in zip(
    ("brightness", "spread", "coverage"), stats(image, out_masks), host_stats, strict=True
  ):
    assert abs(d.mean() - x.mean()) < 4 * x.std() / np.sqrt(n) + 1e-6, name
    assert abs(d.std() / x.std() - 1) < 0.2, name
    assert _ks(d, x) < 0.15, name  # ~ the 1% critical value at n = 256
