"""Where the project keeps what it computes once: converted weights, text embeddings."""

from __future__ import annotations

import os
import pathlib


def cache_root() -> pathlib.Path:
  """$XDG_CACHE_HOME/controlvla_jax, by default ~/.cache/controlvla_jax."""
  base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
  return pathlib.Path(base) / "controlvla_jax"
