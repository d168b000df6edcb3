"""Merging a pre-trained state into a freshly initialized (larger) one, checked leaf by leaf.

Every parameter of the target must come from the pre-trained state with the same shape and
dtype, except those matching `new_pattern` (the object branch), which keep their init values.
Anything else - missing, extra or mis-shaped - is one error that lists all offenders: no weight
is ever dropped or kept from init silently.
"""

from __future__ import annotations

import re

from flax import nnx

from controlvla_jax.nnx_utils import flat_state, path_str, value


def merge_pretrained(
  target: nnx.State, pretrained: nnx.State, new_pattern: re.Pattern | str | None
):
  """Returns `target` with every leaf not matching `new_pattern` replaced by the pre-trained one.

  Args:
    target: the freshly initialized state (concrete arrays), e.g. of the policy with the branch.
    pretrained: the restored pre-trained state; its tree may lack exactly the new parameters.
    new_pattern: regex (searched in 'a/b/c' paths) of the parameters that are new in the target.
  Returns:
    (merged state, list of the paths taken from init).
  """
  pattern = re.compile(new_pattern) if isinstance(new_pattern, str) else new_pattern
  tgt, src = flat_state(target), flat_state(pretrained)
  problems, from_init = [], []
  for path, leaf in tgt.items():
    is_new = pattern is not None and pattern.search(path) is not None
    if path not in src:
      (from_init if is_new else problems).append(path if is_new else f"missing: {path}")
      continue
    if is_new:
      problems.append(f"pre-trained state already has new parameter: {path}")
      continue
    a, b = _shape_dtype(leaf), _shape_dtype(src[path])
    if a != b:
      problems.append(f"mis-shaped: {path}: expected {a}, checkpoint has {b}")
  problems += [f"extra: {p}" for p in src if p not in tgt]
  if problems:
    raise ValueError("pre-trained state does not fit the target:\n  " + "\n  ".join(problems))
  merged = []
  for path, leaf in nnx.to_flat_state(target):
    key = path_str(path)
    merged.append((path, leaf.replace(value(src[key])) if key in src else leaf))
  return nnx.from_flat_state(merged), from_init


def _shape_dtype(leaf):
  v = value(leaf)
  return tuple(v.shape), str(v.dtype)
