"""Small helpers over NNX modules and state shared by models, weights, training and tests.

A parameter is named by its path joined with "/" ("denoiser/layers/0/cross_attn/key/kernel"):
the name the trainable filter's regexes, the optimizer's labels, weight conversion and the
checkpoint checks all match against.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import jax
from flax import nnx

M = TypeVar("M", bound=nnx.Module)


def path_str(path: Iterable[Any]) -> str:
  """An NNX state path (a tuple of keys and indices) as one "a/b/0/c" string."""
  return "/".join(str(k) for k in path)


def flat_state(state: nnx.State) -> dict[str, Any]:
  """{"a/b/c": leaf} for every leaf of `state`, in NNX's flat order."""
  return {path_str(p): v for p, v in nnx.to_flat_state(state)}


def abstract(create: Callable[[jax.Array], M]) -> M:
  """The module `create(init_key)` builds, with jax.ShapeDtypeStruct leaves: nothing allocated.

  What restores, weight loads and sharding rules check against (`nnx.split` it for the graphdef
  and the abstract state). The key's value cannot matter: only shapes and dtypes come out.
  """
  return nnx.eval_shape(lambda: create(jax.random.key(0)))
