"""One results file of JSON lines, read and appended the same way by every runner (the study's
trials, the sweep's cells, the delay study's cells, the reruns).

A runner's unit of work is a cell; a cell is done when its lines are in the file, so a stopped
runner resumes at the next cell. `Grid.key` names the cell a line belongs to.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Callable


def read(path: pathlib.Path) -> list[dict]:
  """Every line of a JSONL file ([] when it does not exist; blank lines skipped)."""
  path = pathlib.Path(path)
  if not path.exists():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append(path: pathlib.Path, rows: list[dict]) -> None:
  """Appends rows in one write to an O_APPEND file, so that processes that share the file never
  interleave their lines."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
  try:
    os.write(fd, "".join(json.dumps(r) + "\n" for r in rows).encode())
  finally:
    os.close(fd)


@dataclasses.dataclass(frozen=True)
class Grid:
  """A results file and the key of the cell each of its lines belongs to."""

  path: pathlib.Path
  key: Callable[[dict], tuple]

  def rows(self) -> list[dict]:
    return read(self.path)

  def done(self) -> set[tuple]:
    """The keys of the cells whose lines are in the file."""
    return {self.key(r) for r in self.rows()}

  def add(self, rows: list[dict]) -> None:
    append(self.path, rows)
