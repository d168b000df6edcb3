"""The study's statistics: the CMH test against hand-computed and published numbers (scipy, where
installed, only as a cross-check), Holm on a known example, the paired cluster bootstrap, and the
per-task comparison on synthetic trials."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlvla_jax.studies import significance

# R's `mantelhaen.test` example (Rabbits: penicillin level strata; rows: delay none / 1.5 h,
# columns: cured / died). R reports Mantel-Haenszel X-squared = 3.9286, p-value = 0.04747.
RABBITS = [
  [[0, 6], [0, 5]],
  [[3, 3], [0, 6]],
  [[6, 0], [2, 4]],
  [[5, 1], [6, 0]],
  [[2, 0], [5, 0]],
]


def _mh_terms(table):
  (a, b), (c, d) = table
  n = a + b + c + d
  e = (a + b) * (a + c) / n
  v = (a + b) * (c + d) * (a + c) * (b + d) / (n * n * (n - 1))
  return a - e, v


def test_cmh_published_example():
  r = significance.cmh_test(RABBITS)
  assert r.statistic == pytest.approx(3.9286, abs=1e-4)
  assert r.p_value == pytest.approx(0.04747, abs=1e-5)
  # By hand: sum ad/n = 3*6/12 + 6*4/12 = 3.5; sum bc/n = 1*6/12 = 0.5.
  assert r.odds_ratio == pytest.approx(7.0)
  assert r.informative_strata == 3  # the first and last strata are all-died / all-cured


def test_cmh_hand_computed_two_strata():
  tables = {0: [[8, 2], [3, 7]], 1: [[6, 4], [4, 6]]}
  # Stratum 0: n 20, E = 10*11/20 = 5.5, V = 10*10*11*9/(400*19); stratum 1: E = 5,
  # V = 10*10*10*10/(400*19).
  dev = (8 - 5.5) + (6 - 5)
  var = 9900 / 7600 + 10000 / 7600
  expected = (abs(dev) - 0.5) ** 2 / var
  r = significance.cmh_test(tables)
  assert r.statistic == pytest.approx(expected)
  assert r.p_value == pytest.approx(math.erfc(math.sqrt(expected / 2)))
  assert r.odds_ratio == pytest.approx((8 * 7 / 20 + 6 * 6 / 20) / (2 * 3 / 20 + 4 * 4 / 20))
  raw = significance.cmh_test(tables, correction=False)
  assert raw.statistic == pytest.approx(dev**2 / var)
  assert raw.p_value < r.p_value


def test_chi2_tail_matches_scipy():
  scipy_stats = pytest.importorskip("scipy.stats")
  for x in (0.01, 0.5, 1.0, 3.84, 10.0, 40.0):
    assert significance.chi2_1df_sf(x) == pytest.approx(scipy_stats.chi2.sf(x, 1), rel=1e-9)
  assert significance.chi2_1df_sf(0.0) == 1.0


def test_cmh_symmetric_in_arms_and_outcomes():
  tables = [[[7, 3], [2, 8]], [[5, 5], [3, 7]], [[9, 1], [6, 4]]]
  r = significance.cmh_test(tables)
  swapped_arms = significance.cmh_test([[t[1], t[0]] for t in tables])
  swapped_outcomes = significance.cmh_test([[t[0][::-1], t[1][::-1]] for t in tables])
  for s in (swapped_arms, swapped_outcomes):
    assert s.statistic == pytest.approx(r.statistic)
    assert s.p_value == pytest.approx(r.p_value)
    assert s.odds_ratio == pytest.approx(1 / r.odds_ratio)
  # The stratum labels and order do not matter.
  assert significance.cmh_test(
    dict(zip((7, 3, 5), tables[::-1], strict=True))
  ).p_value == pytest.approx(r.p_value)


@pytest.mark.parametrize("table", [[[12, 3], [5, 10]], [[2, 8], [9, 1]], [[4, 4], [1, 6]]])
def test_cmh_single_stratum_is_the_corrected_mh_chi_square(table):
  dev, var = _mh_terms(table)
  r = significance.cmh_test([table])
  assert r.statistic == pytest.approx((abs(dev) - 0.5) ** 2 / var)
  (a, b), (c, d) = table
  assert r.odds_ratio == pytest.approx(a * d / (b * c))
  scipy_stats = pytest.importorskip("scipy.stats")
  # The MH variance divides by n - 1 where Pearson's divides by n: CMH = Yates * (n - 1) / n.
  n = sum(map(sum, table))
  yates = scipy_stats.chi2_contingency(table, correction=True).statistic
  pearson = scipy_stats.chi2_contingency(table, correction=False).statistic
  assert r.statistic == pytest.approx(yates * (n - 1) / n)
  assert significance.cmh_test([table], correction=False).statistic == pytest.approx(
    pearson * (n - 1) / n
  )


def test_cmh_correction_floors_at_zero():
  # [[3, 2], [3, 3]]: E = 5 * 6 / 11, so a - E = 0.27, under the 0.5 of the correction.
  dev, _ = _mh_terms([[3, 2], [3, 3]])
  assert 0 < abs(dev) < 0.5
  r = significance.cmh_test([[[3, 2], [3, 3]]])
  assert r.statistic == 0.0 and r.p_value == 1.0


def test_cmh_degenerate_strata():
  informative = [[[8, 2], [3, 7]]]
  base = significance.cmh_test(informative)
  # All-success, all-failure, one-arm-empty, single-trial and empty strata change nothing.
  padded = informative + [
    [[10, 0], [10, 0]],
    [[0, 10], [0, 10]],
    [[0, 0], [4, 6]],
    [[1, 0], [0, 0]],
    [[0, 0], [0, 0]],
  ]
  r = significance.cmh_test(padded)
  assert r.statistic == pytest.approx(base.statistic)
  assert r.p_value == pytest.approx(base.p_value)
  assert r.informative_strata == 1
  # Every stratum degenerate: statistic 0, p 1 (documented).
  allx = significance.cmh_test({0: [[10, 0], [10, 0]], 1: [[0, 10], [0, 10]]})
  assert (allx.statistic, allx.p_value, allx.informative_strata) == (0.0, 1.0, 0)
  assert math.isnan(allx.odds_ratio)  # no discordant cell anywhere
  assert significance.cmh_test([]).p_value == 1.0


def test_cmh_zero_cells_odds_ratio():
  assert significance.cmh_test([[[10, 0], [4, 6]]]).odds_ratio == math.inf  # A never fails
  assert significance.cmh_test([[[4, 6], [10, 0]]]).odds_ratio == 0.0  # B never fails
  with pytest.raises(ValueError):
    significance.cmh_test([[[1, 2, 3], [4, 5, 6]]])
  with pytest.raises(ValueError):
    significance.cmh_test([[[1, -1], [4, 5]]])


def test_holm_known_example():
  adj = significance.holm({"a": 0.01, "b": 0.04, "c": 0.03})
  assert list(adj) == ["a", "b", "c"]
  assert adj == pytest.approx({"a": 0.03, "b": 0.06, "c": 0.06})
  assert significance.holm({"x": 0.5, "y": 0.6, "z": 0.01}) == pytest.approx(
    {"x": 1.0, "y": 1.0, "z": 0.03}
  )
  assert significance.holm({}) == {}
  assert significance.holm({"only": 0.02}) == {"only": 0.02}
  with pytest.raises(ValueError):
    significance.holm({"bad": 1.5})


def test_holm_monotone_and_at_least_raw():
  rng = np.random.default_rng(1)
  p = {f"v{i}": float(x) for i, x in enumerate(rng.random(12) ** 3)}
  adj = significance.holm(p)
  order = sorted(p, key=p.get)
  assert all(adj[a] <= adj[b] for a, b in zip(order, order[1:], strict=False))
  assert all(p[k] <= adj[k] <= 1.0 for k in p)


def _trials(variant, rates_by_seed, n_trials, task="pick-place-v3", perturbation=None, rng=None):
  """Synthetic trials: per seed, success of layout i drawn with that seed's rate for the arm."""
  rng = rng or np.random.default_rng(0)
  out = []
  for seed, rate in rates_by_seed.items():
    for i in range(n_trials):
      out.append(
        dict(
          task=task,
          variant=variant,
          seed=seed,
          trial=i,
          success=bool(rng.random() < rate),
          perturbation=perturbation,
        )
      )
  return out


def test_bootstrap_deterministic_and_contains_observed():
  a = _trials("a", {0: 0.7, 1: 0.5, 2: 0.8}, 20, rng=np.random.default_rng(1))
  b = _trials("b", {0: 0.4, 1: 0.3, 2: 0.6}, 20, rng=np.random.default_rng(2))
  r1 = significance.cluster_bootstrap_diff(a, b, n_boot=2000, seed=3)
  r2 = significance.cluster_bootstrap_diff(a, b, n_boot=2000, seed=3)
  assert r1 == r2
  # The replicates depend on the seed (few of them, so the interpolated quantiles differ; with
  # many the quantiles of this discrete statistic land on the same multiple of 1/60).
  few = [significance.cluster_bootstrap_diff(a, b, n_boot=30, seed=s) for s in (3, 4)]
  assert few[0].difference == few[1].difference == r1.difference
  assert (few[0].low, few[0].high) != (few[1].low, few[1].high)
  observed = (sum(t["success"] for t in a) - sum(t["success"] for t in b)) / 60
  assert r1.difference == pytest.approx(observed)
  assert r1.low <= observed <= r1.high
  assert (r1.seeds, r1.pairs, r1.unpaired_a, r1.unpaired_b) == (3, 60, 0, 0)
  # Order of the trials does not matter.
  assert significance.cluster_bootstrap_diff(a[::-1], b, n_boot=2000, seed=3) == r1


def test_bootstrap_shrinks_with_more_trials():
  def width(n):
    a = _trials("a", {0: 0.6, 1: 0.6, 2: 0.6}, n, rng=np.random.default_rng(5))
    b = _trials("b", {0: 0.4, 1: 0.4, 2: 0.4}, n, rng=np.random.default_rng(6))
    r = significance.cluster_bootstrap_diff(a, b, n_boot=2000, seed=0)
    return r.high - r.low

  small, large = width(10), width(200)
  assert large < 0.5 * small


def test_bootstrap_is_paired():
  # Identical outcomes layout by layout: every replicate's difference is exactly 0.
  a = _trials("a", {0: 0.5, 1: 0.5}, 15, rng=np.random.default_rng(7))
  b = [dict(t, variant="b") for t in a]
  r = significance.cluster_bootstrap_diff(a, b, n_boot=500)
  assert (r.difference, r.low, r.high) == (0.0, 0.0, 0.0)
  # Unpaired trials are left out and counted; duplicates are refused.
  r = significance.cluster_bootstrap_diff(a + [dict(a[0], trial=99)], b, n_boot=100)
  assert (r.pairs, r.unpaired_a, r.unpaired_b) == (30, 1, 0)
  with pytest.raises(ValueError, match="two trials"):
    significance.cluster_bootstrap_diff(a + [a[0]], b, n_boot=100)
  with pytest.raises(ValueError):
    significance.cluster_bootstrap_diff(a, [dict(t, seed=9) for t in b], n_boot=100)


def test_bootstrap_seed_clusters_widen_the_interval():
  # The same pooled outcomes; in `clustered` the whole difference sits in one seed. Resampling
  # seeds sees that and gives a wider interval than when the seeds agree.
  n = 30
  ref = [
    dict(task="t", variant="a", seed=s, trial=i, success=True) for s in range(3) for i in range(n)
  ]
  even = [dict(t, variant="b", success=t["trial"] % 3 != 0) for t in ref]
  clustered = [dict(t, variant="b", success=t["seed"] != 0) for t in ref]
  r_even = significance.cluster_bootstrap_diff(ref, even, n_boot=2000)
  r_clus = significance.cluster_bootstrap_diff(ref, clustered, n_boot=2000)
  assert r_even.difference == pytest.approx(r_clus.difference)
  assert r_clus.high - r_clus.low > 2 * (r_even.high - r_even.low)


def _study():
  rng = np.random.default_rng(11)
  seeds = (0, 1, 2)
  trials = []
  trials += _trials("controlvla", dict.fromkeys(seeds, 0.9), 20, rng=rng)
  trials += _trials("dp_scratch", dict.fromkeys(seeds, 0.2), 20, rng=rng)
  trials += _trials("no_zero_init", dict.fromkeys(seeds, 0.85), 20, rng=rng)
  trials += _trials("controlvla", dict.fromkeys(seeds, 0.1), 20, perturbation="lighting", rng=rng)
  trials += _trials("dp_scratch", dict.fromkeys(seeds, 0.9), 20, perturbation="lighting", rng=rng)
  trials += _trials("controlvla", dict.fromkeys(seeds, 0.5), 20, task="other-v3", rng=rng)
  return trials


def test_compare_dominating_arm():
  trials = _study()
  rows = significance.compare(trials, "pick-place-v3", n_boot=2000)
  assert [r.variant for r in rows] == ["dp_scratch", "no_zero_init"]
  dp, nz = rows
  assert dp.trials == 60 and nz.trials == 60
  ref_k = sum(
    t["success"]
    for t in trials
    if t["variant"] == "controlvla" and t["task"] == "pick-place-v3" and t["perturbation"] is None
  )
  assert dp.ref_successes == ref_k
  assert dp.difference == pytest.approx((dp.ref_successes - dp.successes) / 60)
  assert dp.p_value < 1e-6 and dp.holm_p < 1e-5
  assert dp.diff_low > 0.4
  assert dp.odds_ratio > 10
  assert dp.holm_p == pytest.approx(min(1.0, 2 * dp.p_value))  # the smaller of two p-values
  assert nz.p_value > 0.05 and nz.holm_p >= nz.p_value
  assert nz.diff_low < 0 < nz.diff_high
  assert [c.seed for c in dp.per_seed] == [0, 1, 2]
  assert sum(c.successes for c in dp.per_seed) == dp.successes
  assert all(c.trials == 20 for c in dp.per_seed)
  assert dp.ref_interval[0] <= dp.ref_rate <= dp.ref_interval[1]
  # The CMH of the row is that of its per-seed tables.
  cmh = significance.cmh_test(
    [
      [[c.ref_successes, c.trials - c.ref_successes], [c.successes, c.trials - c.successes]]
      for c in dp.per_seed
    ]
  )
  assert cmh.p_value == pytest.approx(dp.p_value)


def test_compare_perturbation_and_errors():
  trials = _study()
  rows = significance.compare(trials, "pick-place-v3", perturbation="lighting", n_boot=500)
  assert [r.variant for r in rows] == ["dp_scratch"]
  (r,) = rows
  assert r.difference < 0 and r.diff_high < 0 and r.odds_ratio < 0.1
  assert r.holm_p == pytest.approx(r.p_value)  # one comparison: no adjustment
  assert significance.compare(trials, "other-v3", n_boot=100) == []
  with pytest.raises(ValueError, match="reference"):
    significance.compare(trials, "missing-v3")


def test_comparison_table():
  rows = significance.compare(_study(), "pick-place-v3", n_boot=500)
  table = significance.comparison_table(rows).splitlines()
  assert len(table) == 2 + len(rows)
  assert table[0].startswith("| arm | controlvla k/n")
  for col in ("MH odds ratio", "CMH p", "Holm p", "[95% CI]"):
    assert col in table[0]
  dp = rows[0]
  assert table[2].startswith(f"| dp_scratch | {dp.ref_successes}/60 ")
  assert f"{100 * dp.difference:+.1f} pp" in table[2]
  assert all(line.count("|") == 8 for line in table)
