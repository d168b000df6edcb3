"""The delay study's table and figure from result lines (no rollouts)."""

from controlvla_jax.studies import delay_study


def _row(execution, delay, seed, success, seams, prefix_mode="soft"):
  return {
    "execution": execution,
    "delay_steps": delay,
    "seed": seed,
    "prefix_mode": prefix_mode,
    "successes": sum(success),
    "trials": len(success),
    "success": success,
    "trial_steps": [50 if s else 200 for s in success],
    "seam_jump_mm": seams,
    "seams": [3] * len(success),
    "step_mm": [2.0] * len(success),
    "held_steps": [delay] * len(success),
  }


def test_cells_pool_the_seeds_and_the_table_lists_every_mode_and_delay(tmp_path):
  rows = [
    _row("sync", 0, 0, [True, False], [1.0, None]),
    _row("sync", 0, 1, [True, True], [3.0, 2.0]),
    _row("rtc", 4, 0, [False, False], [0.5, 0.5]),
    _row("rtc", 4, 0, [True, False], [0.2, 0.4], prefix_mode="hard"),
  ]
  cells = delay_study.cells(rows)
  assert list(cells) == [("sync", 0), ("rtc", 4), ("rtc_hard", 4)]
  sync = cells[("sync", 0)]
  assert (sync["k"], sync["n"], sync["seeds"]) == (3, 4, 2)
  assert sync["seam_mm"] == 2.0 and sync["steps_success"] == 50 and sync["steps"] == 87.5
  assert cells[("rtc", 4)]["steps_success"] is None
  text = delay_study.table(rows)
  assert "| sync | 0 | 3/4 (75%) |" in text and "| rtc_hard | 4 | 1/2 (50%) |" in text
  assert delay_study.plot(rows, tmp_path / "fig.png").stat().st_size > 1000


def test_comparisons_pair_the_strata_both_modes_ran():
  rows = [
    _row("rtc", 2, 0, [True, True, False], [10.0, 20.0, None]),
    _row("async", 2, 0, [False, False, False], [30.0, 25.0, 40.0]),
    _row("rtc", 4, 1, [True, True], [5.0, 5.0]),
    _row("async", 4, 1, [True, False], [15.0, 9.0]),
    _row("async", 6, 1, [True], [1.0]),  # rtc did not run it: left out
    _row("rtc", 0, 0, [True], [1.0]),  # delay 0: left out
    _row("async", 0, 0, [False], [1.0]),
  ]
  text = delay_study.comparisons(rows)
  line = next(x for x in text.splitlines() if x.startswith("| async |"))
  assert "| 2 | 4/5 vs 1/5 |" in line
  # Paired seam differences: -20, -5, -10, -4 (the None trial drops its pair): mean -9.8.
  assert "| -9.8 [" in line and "(n=4)" in line
