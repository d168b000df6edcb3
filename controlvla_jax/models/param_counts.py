"""Parameter counts of a policy config by component, computed without allocating (eval_shape)."""

from __future__ import annotations

import collections
import re

import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.models.config import PolicyConfig

CONTROL_KV = "object branch: control attention K_z, V_z"

# Component name -> regex on parameter paths; the first match wins, so order matters.
COMPONENTS = (
  (CONTROL_KV, re.compile(r"/cross_attn/(key_z|value_z)/")),
  ("object branch: control memory positions", re.compile(r"^denoiser/control_pos$")),
  ("object encoder", re.compile(r"^object_encoder/")),
  ("vision encoder", re.compile(r"^vision/")),
  ("vision projection", re.compile(r"^vision_proj/")),
  ("proprio tokens", re.compile(r"^proprio_")),
  ("text projection", re.compile(r"^text_proj/")),
  ("denoiser", re.compile(r"^denoiser/")),
)


def abstract_state(cfg: PolicyConfig) -> nnx.State:
  """The policy's parameters as ShapeDtypeStructs: nothing is allocated."""
  return nnx.state(nnx_utils.abstract(policy_lib.factory(cfg)), nnx.Param)


def count_by_component(cfg: PolicyConfig) -> dict[str, int]:
  counts: dict[str, int] = collections.OrderedDict((name, 0) for name, _ in COMPONENTS)
  for key, leaf in nnx_utils.flat_state(abstract_state(cfg)).items():
    name = next((n for n, rx in COMPONENTS if rx.search(key)), None)
    if name is None:
      raise ValueError(f"parameter {key} belongs to no component; extend COMPONENTS")
    counts[name] += int(np.prod(leaf.shape))
  return counts


def branch_params(cfg: PolicyConfig) -> int:
  """Parameters that the object branch adds (everything matching OBJECT_BRANCH_PATTERN)."""
  return sum(
    int(np.prod(v.shape))
    for p, v in nnx_utils.flat_state(abstract_state(cfg)).items()
    if policy_lib.OBJECT_BRANCH_PATTERN.search(p)
  )
