"""Where the project keeps what it computes once: converted weights, text embeddings."""

from __future__ import annotations

import os
import pathlib


def cache_root() -> pathlib.Path:
  """$XDG_CACHE_HOME/controlvla_jax, by default ~/.cache/controlvla_jax."""
  base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
  return pathlib.Path(base) / "controlvla_jax"


def use_compilation_cache() -> None:
  """JAX's persistent compilation cache in <cache_root>/jax, unless one is set already.

  A study compiles the same train step and sampler for every cell and seed: 1-2 minutes each on
  2 busy cores, a large part of a 2,000-step cell; from the cache a later one loads in seconds.
  """
  import jax

  if jax.config.jax_compilation_cache_dir is None:
    jax.config.update("jax_compilation_cache_dir", str(cache_root() / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
