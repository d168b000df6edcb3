"""What each injected fault cost a run, as a figure and a table (docs/reliability.md).

A record is one fault's measurement, taken by the test that injects it: the steps a rerun had to
train again (`steps_redone`), the documented bound on them (`bound`: 0 where the fault's step is
saved, `train.checkpoint_every` where the run falls back to its newest periodic checkpoint), and
the files left corrupt or half-written (`corrupt_files`). What matters is what lies beyond the
bound; the figure shows both, per fault.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib


@dataclasses.dataclass(frozen=True)
class FaultRecord:
  fault: str  # what was injected
  test: str  # the test that injects it and asserts these numbers
  steps_redone: int  # steps a rerun trains again (or updates skipped)
  bound: int  # the documented most such steps
  corrupt_files: int  # files left corrupt, half-written or with non-finite weights

  @property
  def beyond_bound(self) -> int:
    return max(self.steps_redone - self.bound, 0)


def load(path: str | pathlib.Path) -> list[FaultRecord]:
  return [FaultRecord(**r) for r in json.loads(pathlib.Path(path).read_text())]


def table(records: list[FaultRecord]) -> str:
  """A markdown table, one row per fault."""
  rows = [
    "| fault | test | steps redone | bound | beyond the bound | corrupt files |",
    "| --- | --- | ---: | ---: | ---: | ---: |",
  ]
  rows += [
    f"| {r.fault} | `{r.test}` | {r.steps_redone} | {r.bound} | {r.beyond_bound} | "
    f"{r.corrupt_files} |"
    for r in records
  ]
  return "\n".join(rows) + "\n"


def plot(records: list[FaultRecord], out_png: str | pathlib.Path) -> pathlib.Path:
  """Horizontal bars per fault: steps redone against their bound, and corrupt files."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  names = [r.fault for r in records]
  y = list(range(len(records)))
  fig, (ax1, ax2) = plt.subplots(
    1, 2, figsize=(11, 0.45 * len(records) + 1.6), sharey=True, width_ratios=(3, 1)
  )
  ax1.barh(y, [r.bound for r in records], color="0.85", label="documented bound")
  ax1.barh(y, [r.steps_redone for r in records], height=0.45, color="tab:blue", label="redone")
  ax1.barh(
    y, [r.beyond_bound for r in records], height=0.45, color="tab:red", label="beyond the bound"
  )
  ax1.set(yticks=y, yticklabels=names, xlabel="steps")
  ax1.invert_yaxis()
  ax1.legend(loc="lower right", fontsize=8)
  ax1.set_title(f"steps lost: {sum(r.beyond_bound for r in records)} beyond the bound")
  ax2.barh(y, [r.corrupt_files for r in records], color="tab:red")
  ax2.set(xlabel="files", xlim=(0, max(1, max(r.corrupt_files for r in records))))
  ax2.set_title(f"corrupt files: {sum(r.corrupt_files for r in records)}")
  fig.tight_layout()
  out = pathlib.Path(out_png)
  fig.savefig(out, dpi=100)
  plt.close(fig)
  return out
