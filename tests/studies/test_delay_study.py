"""The delay study's table and figure from trial lines (no rollouts)."""

import json

from controlvla_jax.studies import delay_study


def _cell(mode, delay, seed, success, seams, jerks=None):
  """A cell's trial lines, as `delay_study.trial_line` writes them."""
  jerks = jerks or [1.0] * len(success)
  return [
    {
      "study": "delay",
      "mode": mode,
      "delay": delay,
      "seed": seed,
      "trial": i,
      "success": s,
      "steps": 50 if s else 200,
      "time_to_success": 50 if s else None,
      "seam_jump_mm": j,
      "seams": 3,
      "jerk": k,
      "jerk_achieved": None if k is None else k / 2,
      "step_mm": 2.0,
      "held_steps": delay,
    }
    for i, (s, j, k) in enumerate(zip(success, seams, jerks, strict=True))
  ]


def test_cells_pool_the_seeds_and_the_table_lists_every_mode_and_delay(tmp_path):
  rows = [
    *_cell("sync", 0, 0, [True, False], [1.0, None], [2.0, 4.0]),
    *_cell("sync", 0, 1, [True, True], [3.0, 2.0], [None, 6.0]),
    *_cell("rtc_train", 8, 0, [False, False], [0.5, 0.5]),
    *_cell("rtc_hard", 8, 0, [True, False], [0.2, 0.4]),
  ]
  cells = delay_study.cells(rows)
  assert list(cells) == [("sync", 0), ("rtc_hard", 8), ("rtc_train", 8)]
  sync = cells[("sync", 0)]
  assert (sync["k"], sync["n"], sync["seeds"]) == (3, 4, 2)
  assert sync["seam_mm"] == 2.0 and sync["steps_success"] == 50 and sync["steps"] == 87.5
  assert sync["jerk"] == 4.0 and sync["jerk_achieved"] == 2.0
  assert cells[("rtc_train", 8)]["steps_success"] is None
  text = delay_study.table(rows)
  assert "| sync | 0 | 3/4 (75%) |" in text and "| rtc_train | 8 | 0/2 (0%) |" in text
  assert "| 4.00 / 2.00 |" in text
  assert delay_study.plot(rows, tmp_path / "fig.png").stat().st_size > 1000


def test_comparisons_pair_the_strata_both_modes_ran():
  rows = [
    *_cell("rtc", 2, 0, [True, True, False], [10.0, 20.0, None], [1.0, 2.0, 3.0]),
    *_cell("async", 2, 0, [False, False, False], [30.0, 25.0, 40.0], [4.0, 4.0, 4.0]),
    *_cell("rtc", 4, 1, [True, True], [5.0, 5.0], [1.0, 1.0]),
    *_cell("async", 4, 1, [True, False], [15.0, 9.0], [2.0, 2.0]),
    *_cell("async", 6, 1, [True], [1.0]),  # rtc did not run it: left out
    *_cell("rtc", 0, 0, [True], [1.0]),  # delay 0: left out
    *_cell("async", 0, 0, [False], [1.0]),
  ]
  text = delay_study.comparisons(rows)
  line = next(x for x in text.splitlines() if x.startswith("| async |"))
  assert "| 2 | 4/5 vs 1/5 |" in line
  # Paired seam differences: -20, -5, -10, -4 (the None trial drops its pair): mean -9.8;
  # jerk: -3, -2, -1, -1, -1: mean -1.6.
  assert "| -9.8 [" in line and "(n=4)" in line and "| -1.6 [" in line and "(n=5)" in line


def test_a_file_of_the_earlier_cell_format_reads_as_trial_lines(tmp_path):
  old = {
    "run": "r",
    "task": "t",
    "execution": "rtc",
    "delay_steps": 4,
    "seed": 1,
    "prefix_mode": "hard",
    "successes": 1,
    "trials": 2,
    "success": [True, False],
    "trial_steps": [60, 200],
    "seam_jump_mm": [3.0, None],
    "seams": [2, 0],
    "step_mm": [1.0, 2.0],
    "held_steps": [4, 4],
  }
  path = tmp_path / "delay.jsonl"
  path.write_text(json.dumps(old) + "\n" + json.dumps(_cell("rtc_train", 4, 1, [True], [1.0])[0]))
  grid = delay_study.results(path)
  rows = grid.rows()
  assert [(r["mode"], r["trial"], r["steps"]) for r in rows] == [
    ("rtc_hard", 0, 60),
    ("rtc_hard", 1, 200),
    ("rtc_train", 0, 50),
  ]
  assert rows[0]["time_to_success"] == 60 and rows[1]["jerk"] is None
  assert grid.done() == {("rtc_hard", 4, 1), ("rtc_train", 4, 1)}
