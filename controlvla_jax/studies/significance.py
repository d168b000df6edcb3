"""Significance of the few-shot study's comparisons: one variant (arm) against the reference.

In the study every variant is fine-tuned with a few training seeds and each fine-tuned policy is
evaluated on the same test layouts: for a given training seed, trial index i is the same initial
layout for every variant. Two facts follow, and every test here respects both:

- Training seeds are clusters. Trials of one fine-tuned policy share its weights, so they are not
  independent draws; a seed that trained badly pulls all of its trials down together. Pooling all
  trials into one 2x2 table and running a chi-square (or a Wilson interval on the difference) would
  treat n trials as n independent samples and overstate the evidence.
- Layouts are paired. Arm A and arm B meet the same layouts, so easy and hard layouts affect both
  alike; resampling them jointly removes that noise from the difference.

The module implements:

- `cmh_test`: the Cochran-Mantel-Haenszel test of "no association between arm and success" over
  2x2 tables stratified by training seed, with the Mantel-Haenszel common odds ratio. Stratifying
  compares the arms within each seed and so keeps a seed effect out of the arm effect.
- `cluster_bootstrap_diff`: the success-rate difference A - B with a percentile interval from a
  two-stage bootstrap: training seeds (clusters) resampled with replacement, then, within each
  drawn seed, its paired trial indices resampled with replacement, the same indices for both arms.
- `holm`: Holm-Bonferroni adjusted p-values, for the several arms compared with one reference.
- `compare` / `comparison_table`: the rows of one task's comparison (every arm against the
  reference) and their Markdown table.

Per-arm rate intervals are the Wilson intervals of `evaluate.wilson_interval`. Pure NumPy and
`math`: the chi-square(1) tail is `erfc(sqrt(x / 2))`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple

import numpy as np

from controlvla_jax.sim.evaluate import wilson_interval

# --------------------------------------------------------------------------- CMH


@dataclasses.dataclass(frozen=True)
class CMHResult:
  statistic: float  # the CMH chi-square (1 df)
  p_value: float  # two-sided: P(chi2_1 >= statistic)
  odds_ratio: float  # Mantel-Haenszel common odds ratio (success odds of row 0 / row 1)
  informative_strata: int  # strata with non-zero variance (the only ones the statistic uses)


def chi2_1df_sf(x: float) -> float:
  """P(X >= x) for X ~ chi-square with 1 degree of freedom: erfc(sqrt(x / 2))."""
  return 1.0 if x <= 0 else math.erfc(math.sqrt(x / 2))


def cmh_test(
  table_by_stratum: Mapping[object, Sequence[Sequence[int]]] | Iterable[Sequence[Sequence[int]]],
  correction: bool = True,
) -> CMHResult:
  """Cochran-Mantel-Haenszel test over 2x2 tables, one per stratum (training seed).

  Each table is [[a_success, a_fail], [b_success, b_fail]]; `table_by_stratum` maps a stratum's
  key to its table (or is a plain sequence of tables). With a_k = a_success of stratum k,
  n_k its total, and its margins,

    E_k   = (a_success + a_fail)(a_success + b_success) / n_k
    V_k   = (a_success + a_fail)(b_success + b_fail)(a_success + b_success)(a_fail + b_fail)
            / (n_k^2 (n_k - 1))
    CMH   = (|sum_k (a_k - E_k)| - 0.5)^2 / sum_k V_k     (0.5: continuity correction)

  With `correction`, |sum (a_k - E_k)| - 0.5 is floored at 0 (as scipy's Yates correction is), so
  a deviation under 0.5 gives statistic 0 (R's mantelhaen.test leaves such a deviation
  uncorrected instead). p = erfc(sqrt(CMH / 2)).

  Degenerate strata: a stratum whose trials all succeeded or all failed, or in which one arm has
  no trials (or with n_k < 2), has V_k = 0 and a_k = E_k exactly; it carries no information about
  the arms and adds nothing to either sum. When every stratum is degenerate (sum V_k = 0) the
  statistic is 0.0 and p = 1.0: there is no evidence of a difference.

  Common odds ratio: OR_MH = sum_k (a_success b_fail / n_k) / sum_k (a_fail b_success / n_k),
  without adding 0.5 to zero cells (that would invent data). Zero cells are reported as they are:
  numerator 0 and denominator > 0 -> 0.0; numerator > 0 and denominator 0 -> inf (e.g. arm A never
  failed where arm B ever succeeded); both 0 -> nan (no discordant information at all).
  """
  tables = table_by_stratum.values() if isinstance(table_by_stratum, Mapping) else table_by_stratum
  deviation = variance = or_num = or_den = 0.0
  informative = 0
  for table in tables:
    t = np.asarray(table, dtype=float)
    if t.shape != (2, 2) or (t < 0).any():
      raise ValueError(f"each stratum must be a 2x2 table of non-negative counts, got {table!r}")
    (a, b), (c, d) = (float(x) for x in t[0]), (float(x) for x in t[1])
    n = a + b + c + d
    if n == 0:
      continue
    or_num += a * d / n
    or_den += b * c / n
    if n < 2:
      continue  # one trial: a margin is 0, so V_k = 0 and a_k = E_k
    v = (a + b) * (c + d) * (a + c) * (b + d) / (n * n * (n - 1))
    if v == 0:
      continue  # degenerate stratum: a_k = E_k exactly
    informative += 1
    deviation += a - (a + b) * (a + c) / n
    variance += v
  if or_den > 0:
    odds_ratio = or_num / or_den
  else:
    odds_ratio = math.inf if or_num > 0 else math.nan
  if variance == 0:
    return CMHResult(0.0, 1.0, odds_ratio, 0)
  dev = abs(deviation)
  if correction:
    dev = max(dev - 0.5, 0.0)
  statistic = dev * dev / variance
  return CMHResult(statistic, chi2_1df_sf(statistic), odds_ratio, informative)


# --------------------------------------------------------------------------- pairing


def _key(trial: Mapping) -> tuple[int, int]:
  return int(trial["seed"]), int(trial["trial"])


def _by_cell(trials: Iterable[Mapping], arm: str) -> dict[tuple[int, int], bool]:
  out: dict[tuple[int, int], bool] = {}
  for t in trials:
    k = _key(t)
    if k in out:
      raise ValueError(
        f"arm {arm}: two trials with seed {k[0]} and trial index {k[1]}; filter the trials to one "
        "task, variant, perturbation (and demo count) first"
      )
    out[k] = bool(t["success"])
  return out


def _paired(
  trials_a: Iterable[Mapping], trials_b: Iterable[Mapping]
) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], int, int]:
  """{seed: (successes of A, successes of B) over that seed's shared trial indices, sorted}.

  Only (seed, trial index) cells evaluated for both arms are kept (the design is paired); also
  returns how many trials of A and of B had no partner and were left out.
  """
  a, b = _by_cell(trials_a, "A"), _by_cell(trials_b, "B")
  shared = sorted(a.keys() & b.keys())
  per_seed: dict[int, tuple[list[bool], list[bool]]] = {}
  for seed, idx in shared:
    sa, sb = per_seed.setdefault(seed, ([], []))
    sa.append(a[seed, idx])
    sb.append(b[seed, idx])
  out = {s: (np.asarray(sa, bool), np.asarray(sb, bool)) for s, (sa, sb) in per_seed.items()}
  return out, len(a) - len(shared), len(b) - len(shared)


class Discordant(NamedTuple):
  a_only: int  # paired trials that A solved and B did not
  b_only: int  # paired trials that B solved and A did not
  per_seed: dict  # seed -> (a_only, b_only)


def discordant(trials_a: Iterable[Mapping], trials_b: Iterable[Mapping]) -> Discordant:
  """The discordant pairs of two arms over their shared (seed, trial index) cells: what a paired
  test of the two rests on (the concordant pairs carry no evidence either way)."""
  per_seed, _, _ = _paired(trials_a, trials_b)
  counts = {s: (int((a & ~b).sum()), int((b & ~a).sum())) for s, (a, b) in per_seed.items()}
  return Discordant(
    sum(a for a, _ in counts.values()),
    sum(b for _, b in counts.values()),
    dict(sorted(counts.items())),
  )


# --------------------------------------------------------------------------- bootstrap


@dataclasses.dataclass(frozen=True)
class BootstrapDiff:
  difference: float  # observed rate(A) - rate(B) over the paired trials
  low: float  # percentile interval of the bootstrap distribution
  high: float
  level: float
  n_boot: int
  seeds: int  # clusters
  pairs: int  # paired (seed, trial index) cells used
  unpaired_a: int  # trials of A without a partner in B (left out)
  unpaired_b: int


def _bootstrap_paired(
  per_seed: Mapping[int, tuple[np.ndarray, np.ndarray]],
  n_boot: int,
  seed: int,
  level: float,
) -> tuple[float, float, float]:
  """(observed difference, low, high) of the two-stage paired cluster bootstrap."""
  seeds = sorted(per_seed)
  # Per seed, the paired difference of each trial index: +1, 0 or -1.
  diffs = [per_seed[s][0].astype(np.int64) - per_seed[s][1].astype(np.int64) for s in seeds]
  sizes = np.array([len(d) for d in diffs])
  observed = float(sum(d.sum() for d in diffs) / sizes.sum())
  width = int(sizes.max())
  padded = np.zeros((len(seeds), width), np.int64)
  for i, d in enumerate(diffs):
    padded[i, : len(d)] = d
  rng = np.random.default_rng(seed)
  stats = np.empty(n_boot)
  chunk = max(1, 2_000_000 // (len(seeds) * width))  # replicates per batch: bounded memory
  for start in range(0, n_boot, chunk):
    m = min(chunk, n_boot - start)
    drawn = rng.integers(0, len(seeds), size=(m, len(seeds)))  # stage 1: clusters
    n = sizes[drawn]  # (m, S): trials of each drawn seed
    # Stage 2: within each drawn seed, n of its trial indices with replacement (the same index for
    # both arms, which is why the paired difference is what is drawn). Slots past n are masked.
    idx = np.floor(rng.random((m, len(seeds), width)) * n[..., None]).astype(np.int64)
    values = padded[drawn[..., None], idx]
    mask = np.arange(width) < n[..., None]
    stats[start : start + m] = (values * mask).sum(axis=(1, 2)) / n.sum(axis=1)
  alpha = (1 - level) / 2
  low, high = np.quantile(stats, [alpha, 1 - alpha])
  return observed, float(low), float(high)


def cluster_bootstrap_diff(
  trials_a: Iterable[Mapping],
  trials_b: Iterable[Mapping],
  n_boot: int = 10000,
  seed: int = 0,
  level: float = 0.95,
) -> BootstrapDiff:
  """Success-rate difference A - B with a percentile interval from a paired cluster bootstrap.

  The trials of each arm (dicts with seed, trial, success; already restricted to one task and
  one perturbation) are paired on (training seed, trial index). Each of `n_boot` replicates draws
  as many training seeds as there are, with replacement, then within each drawn seed as many of
  its trial indices as it has, with replacement, the same indices for both arms, and takes
  (successes of A - successes of B) / trials drawn. The interval is the replicates' (1 - level)/2
  and (1 + level)/2 quantiles. Deterministic given `seed`.

  With a single training seed the first stage is trivial and the interval reflects layout noise
  only (seed-to-seed variation cannot be estimated from one seed). Trials without a partner in the
  other arm are left out and counted in `unpaired_a` / `unpaired_b`.
  """
  if n_boot < 1:
    raise ValueError("n_boot must be at least 1")
  per_seed, unpaired_a, unpaired_b = _paired(trials_a, trials_b)
  if not per_seed:
    raise ValueError("no (seed, trial index) cell was evaluated for both arms")
  observed, low, high = _bootstrap_paired(per_seed, n_boot, seed, level)
  return BootstrapDiff(
    difference=observed,
    low=low,
    high=high,
    level=level,
    n_boot=n_boot,
    seeds=len(per_seed),
    pairs=sum(len(a) for a, _ in per_seed.values()),
    unpaired_a=unpaired_a,
    unpaired_b=unpaired_b,
  )


# --------------------------------------------------------------------------- Holm


def holm(p_values: Mapping[str, float]) -> dict[str, float]:
  """Holm-Bonferroni adjusted p-values (step-down; controls the family-wise error rate).

  With the m p-values sorted ascending, p_(1) <= ... <= p_(m), the adjusted value of the j-th is
  max_{i <= j} min(1, (m - i + 1) p_(i)): monotone in the raw p-values and capped at 1. Returned
  under the same keys.
  """
  items = sorted(p_values.items(), key=lambda kv: kv[1])
  m = len(items)
  out: dict[str, float] = {}
  running = 0.0
  for i, (name, p) in enumerate(items):
    if not 0.0 <= p <= 1.0:
      raise ValueError(f"p-value of {name!r} is {p}, not in [0, 1]")
    running = max(running, min(1.0, (m - i) * p))
    out[name] = running
  return {name: out[name] for name in p_values}


# --------------------------------------------------------------------------- comparison


class SeedCounts(NamedTuple):
  seed: int
  ref_successes: int
  successes: int  # of the arm
  trials: int  # paired trials of this seed (the same for both arms)


@dataclasses.dataclass(frozen=True)
class ComparisonRow:
  task: str
  perturbation: object
  reference: str
  variant: str  # the arm compared with the reference
  ref_successes: int
  successes: int
  trials: int  # paired trials (per arm)
  ref_interval: tuple[float, float]  # Wilson 95% of each arm's rate
  interval: tuple[float, float]
  difference: float  # rate(reference) - rate(variant)
  diff_low: float  # paired cluster bootstrap interval of the difference
  diff_high: float
  cmh_statistic: float
  p_value: float
  holm_p: float  # Holm-adjusted over the variants of the same compare() call
  odds_ratio: float  # MH common odds ratio: success odds of the reference / of the variant
  per_seed: tuple[SeedCounts, ...]
  unpaired: int  # trials of either arm left out for lack of a partner

  @property
  def ref_rate(self) -> float:
    return self.ref_successes / self.trials

  @property
  def rate(self) -> float:
    return self.successes / self.trials


def _matches(trial: Mapping, task: str, perturbation: object) -> bool:
  return trial["task"] == task and trial.get("perturbation") == perturbation


def compare(
  trials: Iterable[Mapping],
  task: str,
  reference: str = "controlvla",
  perturbation: object = None,
  n_boot: int = 10000,
  seed: int = 0,
) -> list[ComparisonRow]:
  """Every other variant evaluated on `task` against `reference`, one row each (sorted by name).

  Only trials of `task` with the given `perturbation` are used (None: in-domain). Each row's
  counts, CMH test (stratified by training seed), odds ratio and bootstrap interval use the same
  paired (seed, trial index) cells; Holm's adjustment runs over the rows of this call.
  """
  selected = [t for t in trials if _matches(t, task, perturbation)]
  by_variant: dict[str, list[Mapping]] = {}
  for t in selected:
    by_variant.setdefault(str(t["variant"]), []).append(t)
  if reference not in by_variant:
    raise ValueError(
      f"no trials of the reference {reference!r} on {task!r} (perturbation {perturbation!r}); "
      f"variants there: {sorted(by_variant)}"
    )
  ref_trials = by_variant[reference]
  partial = []
  for variant in sorted(v for v in by_variant if v != reference):
    per_seed, unpaired_ref, unpaired_arm = _paired(ref_trials, by_variant[variant])
    if not per_seed:
      raise ValueError(f"{variant!r} shares no (seed, trial index) with {reference!r} on {task!r}")
    counts = tuple(
      SeedCounts(s, int(r.sum()), int(v.sum()), len(r)) for s, (r, v) in sorted(per_seed.items())
    )
    tables = {
      c.seed: [[c.ref_successes, c.trials - c.ref_successes], [c.successes, c.trials - c.successes]]
      for c in counts
    }
    cmh = cmh_test(tables)
    diff, low, high = _bootstrap_paired(per_seed, n_boot, seed, 0.95)
    k_ref, k, n = (sum(c[i] for c in counts) for i in (1, 2, 3))
    partial.append(
      dict(
        task=task,
        perturbation=perturbation,
        reference=reference,
        variant=variant,
        ref_successes=k_ref,
        successes=k,
        trials=n,
        ref_interval=wilson_interval(k_ref, n),
        interval=wilson_interval(k, n),
        difference=diff,
        diff_low=low,
        diff_high=high,
        cmh_statistic=cmh.statistic,
        p_value=cmh.p_value,
        odds_ratio=cmh.odds_ratio,
        per_seed=counts,
        unpaired=unpaired_ref + unpaired_arm,
      )
    )
  adjusted = holm({r["variant"]: r["p_value"] for r in partial})
  return [ComparisonRow(**r, holm_p=adjusted[r["variant"]]) for r in partial]


def _pct(x: float) -> str:
  return f"{100 * x:.0f}%"


def p_text(p: float) -> str:
  """A p-value as the tables print it."""
  return "<0.0001" if p < 1e-4 else f"{p:.4f}" if p < 0.01 else f"{p:.3f}"


def _odds(x: float) -> str:
  if math.isnan(x):
    return "n/a"
  return "inf" if math.isinf(x) else f"{x:.2f}"


def comparison_table(rows: Sequence[ComparisonRow]) -> str:
  """The rows of `compare` as a Markdown table (differences in percentage points)."""
  ref = rows[0].reference if rows else "reference"
  head = (
    f"| arm | {ref} k/n [95% CI] | arm k/n [95% CI] | difference {ref} - arm [95% CI] "
    "| MH odds ratio | CMH p | Holm p |"
  )
  lines = [head, "|---|---|---|---|---|---|---|"]
  for r in rows:
    lo_r, hi_r = r.ref_interval
    lo, hi = r.interval
    lines.append(
      f"| {r.variant} "
      f"| {r.ref_successes}/{r.trials} [{_pct(lo_r)}, {_pct(hi_r)}] "
      f"| {r.successes}/{r.trials} [{_pct(lo)}, {_pct(hi)}] "
      f"| {100 * r.difference:+.1f} pp [{100 * r.diff_low:+.1f}, {100 * r.diff_high:+.1f}] "
      f"| {_odds(r.odds_ratio)} | {p_text(r.p_value)} | {p_text(r.holm_p)} |"
    )
  return "\n".join(lines)
