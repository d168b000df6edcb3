"""Rematerialization of a layer (`model.remat`): what its backward pass keeps, what it recomputes.

Policies, applied to every ViT block and every decoder layer:
  none   keep every activation the backward pass needs (fastest, most memory)
  full   keep only the layer's inputs and recompute the rest (~1/3 more FLOPs, least memory)
  dots   keep the matmul outputs without a batch dimension (the dense layers' outputs, not the
         attention scores) and recompute the elementwise work between them
A frozen layer (a ViT in the gradient-masked fine-tuning modes) keeps nothing either way: no
gradient passes through it, so the policy changes nothing there.
"""

from __future__ import annotations

import jax
from flax import nnx

from controlvla_jax import nnx_utils

POLICIES = {
  "none": None,
  "full": jax.checkpoint_policies.nothing_saveable,
  "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


def check(policy: str) -> None:
  if policy not in POLICIES:
    raise ValueError(f"remat={policy!r}; use one of {sorted(POLICIES)}")


def call(module: nnx.Module, policy: str, *args, **kwargs):
  """module(*args, **kwargs), its activations kept as `policy` says (arrays, None or pytrees)."""
  check(policy)
  if policy == "none":
    return module(*args, **kwargs)
  # The parameters enter as an argument of the rematerialized function, not as constants it
  # closes over: the same split as a jit over state (nnx_utils), under jax.checkpoint.
  graphdef, state = nnx.split(module)
  run = nnx_utils.pure(graphdef, type(module).__call__)
  return jax.checkpoint(run, policy=POLICIES[policy])(state, *args, **kwargs)
