"""The released normalizer (min-max positions and gripper, rotations as they are, no clipping) and
the quantile one, on known samples."""

import numpy as np
import pytest

from controlvla_jax.data import normalize


def _stats(x, space="relative_10d", scheme="minmax"):
  s = normalize.Stats.from_samples(x)
  return normalize.NormStats(s, s, space, scheme)


def test_minmax_maps_extremes_to_unit_range_and_keeps_rotations():
  r = np.random.default_rng(0)
  x = r.normal(size=(500, 10)) * np.arange(1, 11)
  x[:, 3:9] = np.clip(x[:, 3:9], -1, 1)
  n = _stats(x).normalize_actions(x)
  for d in (0, 1, 2, 9):
    assert n[:, d].min() == pytest.approx(-1.0, abs=1e-6)
    assert n[:, d].max() == pytest.approx(1.0, abs=1e-6)
  np.testing.assert_allclose(n[:, 3:9], x[:, 3:9], rtol=1e-6)  # rotation entries pass through


def test_minmax_round_trip_is_exact_where_quantiles_clip():
  r = np.random.default_rng(1)
  x = r.standard_t(2, size=(1000, 10))  # heavy tails: 2% of rows lie outside q01..q99
  mm, q = _stats(x), _stats(x, scheme="quantile")
  np.testing.assert_allclose(
    mm.unnormalize_actions(mm.normalize_actions(x)), x, rtol=1e-5, atol=1e-5
  )
  lost = np.abs(q.unnormalize_actions(q.normalize_actions(x)) - x).max(1) > 1e-3
  assert lost.mean() > 0.01  # the quantile scheme clips the tails


def test_constant_dimensions_pass_through_and_old_files_need_the_quantile_scheme():
  x = np.ones((10, 7))
  x[:, 0] = np.arange(10)
  s = _stats(x, "droid_7d")
  assert np.isfinite(s.normalize_actions(x)).all()
  np.testing.assert_allclose(s.unnormalize_actions(s.normalize_actions(x)), x, rtol=1e-6)
  old = s.to_json()
  for k in ("actions", "proprio"):
    old[k].pop("min"), old[k].pop("max")
  del old["scheme"]
  assert normalize.NormStats.from_json(old).scheme == "quantile"
  with pytest.raises(ValueError, match="min/max"):
    normalize.NormStats(
      normalize.NormStats.from_json(old).actions, s.proprio, "droid_7d"
    ).normalize_actions(x)
