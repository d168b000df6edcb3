"""The fault figure and table: a smoke test of the library functions that draw them."""

import json

from controlvla_jax.training import fault_report


def test_fault_figure_and_table(tmp_path):
  records = [
    dict(fault="SIGTERM", test="t1", steps_redone=0, bound=0, corrupt_files=0),
    dict(fault="full disk", test="t2", steps_redone=3, bound=2, corrupt_files=1),
  ]
  path = tmp_path / "faults.json"
  path.write_text(json.dumps(records))
  loaded = fault_report.load(path)
  assert [r.beyond_bound for r in loaded] == [0, 1]
  out = fault_report.plot(loaded, tmp_path / "faults.png")
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  rows = fault_report.table(loaded).splitlines()
  assert len(rows) == 4 and rows[3] == "| full disk | `t2` | 3 | 2 | 1 | 1 |"
