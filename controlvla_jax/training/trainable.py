"""The one trainable filter: it selects the gradients, the optimizer state and what the tests check.

Phases and fine-tuning modes (`finetune.mode`):
  pretrain              every parameter of the policy trains (the text encoder lives outside it).
  finetune, full        the paper's and the released recipe: every parameter of the policy trains
                        (the released workspace builds its optimizer over all but the text tower;
                        its branch-only optimizer is commented out). The default.
  finetune, branch      gradient-masked: only the object branch (object encoder, control K_z/V_z,
                        control positions) trains; frozen parameters have no optimizer state.
  finetune, branch_denoiser
                        gradient-masked: everything but the ViT (the branch, the denoiser and
                        the token projections feeding it).
In the masked modes, parameters matching a regex of `finetune.train_patterns` train too.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Callable

from flax import nnx

from controlvla_jax.config import ExperimentConfig
from controlvla_jax.models.policy import OBJECT_BRANCH_PATTERN
from controlvla_jax.nnx_utils import path_str

# Mode -> what trains besides the object branch (None: everything).
MODES: dict[str, tuple[str, ...] | None] = {
  "full": None,
  "branch": (),
  "branch_denoiser": (r"^(?!vision/)",),
}


def predicate(cfg: ExperimentConfig, phase: str) -> Callable[[str], bool]:
  """'a/b/c' parameter path -> trains or not."""
  if phase not in ("pretrain", "finetune"):
    raise ValueError(f"unknown phase {phase!r}: pretrain or finetune")
  mode = cfg.finetune.mode
  if mode not in MODES:
    renamed = " (object_branch was renamed branch)" if mode == "object_branch" else ""
    close = difflib.get_close_matches(mode, list(MODES), n=1)
    hint = f" Did you mean {close[0]}?" if close and not renamed else ""
    raise ValueError(f"finetune.mode={mode!r}{renamed}; use one of {list(MODES)}.{hint}")
  if phase == "pretrain" or MODES[mode] is None:
    return lambda path: True
  patterns = [re.compile(p) for p in MODES[mode] + tuple(cfg.finetune.train_patterns)]
  if not cfg.model.object_branch and not patterns:
    raise ValueError(
      f"finetune.mode={mode} without an object branch or train_patterns trains nothing"
    )
  return lambda path: bool(
    OBJECT_BRANCH_PATTERN.search(path) or any(p.search(path) for p in patterns)
  )


def nnx_filter(pred: Callable[[str], bool]):
  """The predicate as an nnx filter over Params (for nnx.split / nnx.state)."""
  return lambda path, value: isinstance(value, nnx.Param) and pred(path_str(path))


def split(model: nnx.Module, pred: Callable[[str], bool]):
  """-> graphdef, trainable params, frozen params (every Param lands in exactly one)."""
  graphdef, trainable, frozen, rest = nnx.split(model, nnx_filter(pred), nnx.Param, ...)
  leftovers = [path_str(p) for p, _ in nnx.to_flat_state(rest)]
  if leftovers:
    raise ValueError(
      f"the policy holds non-parameter state the trainer does not handle: {leftovers}"
    )
  if not list(nnx.to_flat_state(trainable)):
    raise ValueError("the trainable filter selects no parameter")
  return graphdef, trainable, frozen
