"""Normalization statistics: computed once (`controlvla stats`), stored as JSON next to the
checkpoint, and applied by the same NumPy code in the input pipeline and in the policy server.

Two schemes (`NormStats.scheme`):
  "minmax"    the released ControlVLA / UMI normalizer, the default: positions and the gripper
              mapped from [min, max] to [-1, 1], rotations (the 6-D entries of relative_10d, which
              already lie in [-1, 1]) passed through, for actions and proprio alike; nothing is
              clipped, so every training target is reproduced exactly (a clipped target is a
              motion the policy can never command: docs/action_targets.md measures it).
  "quantile"  actions from their 1st/99th percentiles to [-1, 1], clipped; proprio standardized.
Dimensions with (almost) no spread pass through, centred, so a constant coordinate never becomes
a division by zero.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class Stats:
  """Per-dimension statistics of one quantity (all arrays [D], float64 in the JSON)."""

  mean: np.ndarray
  std: np.ndarray
  q01: np.ndarray
  q99: np.ndarray
  count: int = 0
  min: np.ndarray | None = None  # None only in files written before min/max were kept
  max: np.ndarray | None = None

  @classmethod
  def from_samples(cls, x_NxD: np.ndarray) -> Stats:
    x = np.asarray(x_NxD, np.float64).reshape(-1, np.shape(x_NxD)[-1])
    if not len(x):
      raise ValueError("cannot compute statistics of zero samples")
    q01, q99 = np.percentile(x, [1.0, 99.0], axis=0)
    return cls(x.mean(0), x.std(0), q01, q99, len(x), x.min(0), x.max(0))

  def to_json(self) -> dict:
    keys = ("mean", "std", "q01", "q99") + (("min", "max") if self.min is not None else ())
    d = {k: np.asarray(getattr(self, k)).tolist() for k in keys}
    return {**d, "count": int(self.count)}

  @classmethod
  def from_json(cls, d: dict) -> Stats:
    keys = ("mean", "std", "q01", "q99") + (("min", "max") if "min" in d else ())
    arrays = {k: np.asarray(d[k], np.float64) for k in keys}
    if len({a.shape for a in arrays.values()}) != 1:
      raise ValueError(
        f"inconsistent statistic shapes: { {k: a.shape for k, a in arrays.items()} }"
      )
    return cls(**arrays, count=int(d.get("count", 0)))

  def reshaped(self, shape: tuple[int, ...]) -> Stats:
    """The same statistics with every array reshaped (flat per-step rows -> [T_a, D])."""
    r = lambda a: None if a is None else np.reshape(a, shape)
    return Stats(
      r(self.mean), r(self.std), r(self.q01), r(self.q99), self.count, r(self.min), r(self.max)
    )

  def bounds(self, scheme: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) that map to -1 and 1."""
    if scheme == "quantile":
      return self.q01, self.q99
    if self.min is None:
      raise ValueError(
        "these statistics have no min/max (written by an older version): "
        "recompute them with `controlvla stats`, or use the quantile scheme"
      )
    return self.min, self.max


def _affine(stats: Stats, scheme: str, keep) -> tuple[np.ndarray, np.ndarray]:
  """(mid, half-span) per dimension ([D], or [T_a, D] per chunk position); `keep` [D] bool dims
  pass through (mid 0, half 1)."""
  lo, hi = stats.bounds(scheme)
  flat = (hi - lo) <= _EPS
  mid = np.where(keep, 0.0, (hi + lo) / 2)
  half = np.where(keep | flat, 1.0, (hi - lo) / 2)
  return mid, half


SCHEMES = ("minmax", "quantile")


@dataclasses.dataclass(frozen=True)
class NormStats:
  """Statistics of the policy's actions and proprio, in the representation the model uses."""

  actions: Stats
  proprio: Stats
  action_space: str = "relative_10d"
  scheme: str = "minmax"  # see the module docstring

  def __post_init__(self):
    if self.scheme not in SCHEMES:
      raise ValueError(f"unknown normalization scheme {self.scheme!r}; expected one of {SCHEMES}")

  def _rotation_dims(self, d: int) -> np.ndarray:
    """The 6-D rotation entries are left as they are: 3..8 of relative_10d's actions and
    absolute proprio, 3..14 of the 16-D relative proprio (two rotations, data/actions.PROPRIO)."""
    keep = np.zeros(d, bool)
    if self.action_space == "relative_10d" and self.scheme == "minmax":
      keep[3 : 15 if d == 16 else 9] = True
    return keep

  @property
  def per_step(self) -> bool:
    """Action statistics per chunk position ([T_a, D], `data.action_stats="per_step"`)."""
    return np.ndim(self.actions.mean) == 2

  def _action_affine(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mid, half) for actions `a` [..., D], or [..., t, D] with per-step statistics: positions
    0..t-1 of the chunk (a prefix of t < T_a actions takes the first t)."""
    mid, half = _affine(
      self.actions, self.scheme, self._rotation_dims(np.shape(self.actions.mean)[-1])
    )
    if self.per_step:
      t = np.shape(a)[-2] if np.ndim(a) >= 2 else 0
      if not 0 < t <= len(mid):
        raise ValueError(
          f"per-step action statistics cover {len(mid)} chunk positions; got actions of shape "
          f"{np.shape(a)}"
        )
      mid, half = mid[:t], half[:t]
    return mid, half

  def normalize_actions(self, a: np.ndarray) -> np.ndarray:
    mid, half = self._action_affine(a)
    out = (np.asarray(a, np.float64) - mid) / half
    return (np.clip(out, -1.0, 1.0) if self.scheme == "quantile" else out).astype(np.float32)

  def unnormalize_actions(self, a: np.ndarray) -> np.ndarray:
    mid, half = self._action_affine(a)
    return (np.asarray(a, np.float64) * half + mid).astype(np.float32)

  def normalize_proprio(self, p: np.ndarray) -> np.ndarray:
    if self.scheme == "quantile":
      std = np.where(self.proprio.std > _EPS, self.proprio.std, 1.0)
      return ((p - self.proprio.mean) / std).astype(np.float32)
    mid, half = _affine(self.proprio, self.scheme, self._rotation_dims(len(self.proprio.mean)))
    return ((np.asarray(p, np.float64) - mid) / half).astype(np.float32)

  def to_json(self) -> dict:
    return {
      "action_space": self.action_space,
      "scheme": self.scheme,
      "actions": self.actions.to_json(),
      "proprio": self.proprio.to_json(),
    }

  @classmethod
  def from_json(cls, d: dict) -> NormStats:
    missing = {"actions", "proprio"} - set(d)
    if missing:
      raise ValueError(f"norm statistics lack {sorted(missing)}")
    # Files written before schemes existed hold quantile-normalized policies.
    return cls(
      Stats.from_json(d["actions"]),
      Stats.from_json(d["proprio"]),
      d.get("action_space", "relative_10d"),
      d.get("scheme", "quantile"),
    )

  def save(self, path: str | pathlib.Path) -> None:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(self.to_json(), indent=1))
    tmp.replace(path)  # atomic: a reader never sees half a file

  @classmethod
  def load(cls, path: str | pathlib.Path) -> NormStats:
    path = pathlib.Path(path)
    if not path.exists():
      raise FileNotFoundError(f"no norm statistics at {path}; run `controlvla stats` first")
    return cls.from_json(json.loads(path.read_text()))
