"""The decisive study's rules, as pure functions of validation counts (configs/sim_decisive.py
states them): the step a run is tested at, its plateau check, the (lr, norm) an arm runs at, a
setting's headroom and a prior's check. A curve is {checkpoint step: (successes, trials)} on
validation layouts; nothing here ever sees a test trial."""

from __future__ import annotations

from controlvla_jax.sim.evaluate import wilson_interval

Curve = dict  # {step: (successes, trials)}


def _rate(kn: tuple[int, int]) -> float:
  return kn[0] / kn[1] if kn[1] else 0.0


def best(curve: Curve) -> tuple[int, tuple[int, int]]:
  """(step, counts) of the highest validation success (the earliest of equals)."""
  step = min(curve, key=lambda s: (-_rate(curve[s]), s))
  return step, curve[step]


def half_width(kn: tuple[int, int]) -> float:
  """Half the width of the 95% Wilson interval of k successes in n."""
  lo, hi = wilson_interval(*kn)
  return (hi - lo) / 2


def selected_step(curve: Curve) -> int:
  """The tested step: the earliest kept checkpoint whose validation success is within one
  Wilson half-width (of the best's interval) of the run's best."""
  _, top = best(curve)
  floor = _rate(top) - half_width(top) - 1e-12
  return min(s for s in curve if _rate(curve[s]) >= floor)


def plateaued(curve: Curve, last: int, points: float) -> bool:
  """Whether the run's last `last` checkpoints are each within `points` of its best."""
  steps = sorted(curve)[-last:]
  top = _rate(best(curve)[1])
  return all(_rate(curve[s]) >= top - points - 1e-12 for s in steps)


def at_selected(curve: Curve) -> tuple[int, int]:
  """The counts at the selected step."""
  return curve[selected_step(curve)]


def choose(curves: dict) -> tuple:
  """The grid point an arm runs at, from {point: curve} in grid order: the highest validation
  success at its selected step, then the highest best success, then the first in grid order."""
  order = list(curves)
  return min(
    order,
    key=lambda p: (-_rate(at_selected(curves[p])), -_rate(best(curves[p])[1]), order.index(p)),
  )


def has_headroom(rates: list[float], ceiling: float) -> bool:
  """A setting has headroom when each headroom arm, at its chosen point and selected step, stays
  below `ceiling` on validation."""
  return all(r < ceiling for r in rates)


def prior_wins(prior: dict, scratch: dict) -> list[str]:
  """The tasks a prior wins: its successes {task: (k, n)} above single-task scratch's at the
  scratch run's selected step ({task: curve}) on the same validation layouts."""
  return [t for t in prior if t in scratch and _rate(prior[t]) > _rate(at_selected(scratch[t]))]
