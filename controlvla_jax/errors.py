"""The one error type for mistakes in what a user gave: a config, an override, a path, a run.

The CLI prints a `UserError` as one line with its hint and exits 2 (the traceback only with
`--debug`); anything else is a bug and keeps its traceback. It subclasses ValueError so callers
that catch bad values keep working.
"""

from __future__ import annotations


class UserError(ValueError):
  """A message saying what is wrong, and a hint saying what to do about it."""

  def __init__(self, message: str, hint: str = ""):
    super().__init__(message)
    self.message, self.hint = message, hint

  def __str__(self) -> str:
    return f"{self.message} ({self.hint})" if self.hint else self.message
