"""The request's `action_prefix`: checks, and the per-position weights the sampler reads.

A prefix is what the robot will execute (and, in soft mode, may go on to execute) for the times
of the reply's first actions: float32 [P, D_a] in the reply's own units (unnormalized `actions`,
relative to the request's query pose), 0 < P < T_a. Modes:

  hard  inpainting: the reply's actions[0:P] equal the prefix (models/diffusion.py for the
        diffusion head, models/flow.py for the flow head).
  soft  real-time chunking's guidance (Black et al. 2025: defined there for flow matching, the
        flow head's; pseudo-inverse guidance on DDIM's x0 for the diffusion head). The first
        `prefix_frozen` positions (default all P) get weight 1; the rest of the prefix, the
        overlap with the previous chunk that the robot will not necessarily execute, gets RTC's
        decaying weights c (e^c - 1) / (e - 1) with c = (P - i) / (P - f + 1); positions from P
        on are free.

A policy trained with training-time real-time chunking (train.rtc_max_delay > 0) needs neither:
the server serves every prefix as `clean`, the actions the robot will surely execute (hard: all
P; soft: the first `prefix_frozen`) kept clean at every denoising step (models/prefix_training.py),
so the reply's actions there equal them; the rest of a soft prefix is not read.

NumPy only: the server checks a request here before anything reaches the policy thread.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from controlvla_jax.serving.request import ObservationError, PrefixRequest

MODES = ("hard", "soft")
DEFAULT_MODE = "soft"
KEYS = ("action_prefix", "prefix_mode", "prefix_frozen")  # request fields beside `observation`


def parse(request: dict[str, Any], action_horizon: int, action_dim: int) -> PrefixRequest | None:
  """The request's prefix fields, checked (ObservationError); None when it has no prefix."""
  if "action_prefix" not in request:
    if "prefix_mode" in request or "prefix_frozen" in request:
      raise ObservationError("'prefix_mode' and 'prefix_frozen' go with 'action_prefix'")
    return None
  a = request["action_prefix"]
  if not isinstance(a, np.ndarray) or a.dtype.newbyteorder("=") != np.dtype(np.float32):
    got = a.dtype.str if isinstance(a, np.ndarray) else type(a).__name__
    raise ObservationError(f"'action_prefix' must be a float32 array map, got {got}")
  if a.ndim != 2 or a.shape[1] != action_dim or not 0 < a.shape[0] < action_horizon:
    raise ObservationError(
      f"'action_prefix' must have shape [d, {action_dim}] with 0 < d < "
      f"{action_horizon} (the reply's action_horizon), got {list(a.shape)}"
    )
  if not np.isfinite(a).all():
    raise ObservationError("'action_prefix' holds NaN or infinite values")
  mode = request.get("prefix_mode", DEFAULT_MODE)
  if mode not in MODES:
    raise ObservationError(f"'prefix_mode' must be one of {list(MODES)}, got {mode!r}")
  length = a.shape[0]
  frozen = request.get("prefix_frozen", length)
  if mode == "hard" and "prefix_frozen" in request:
    raise ObservationError(
      "'prefix_frozen' goes with prefix_mode 'soft' (a hard prefix is all kept)"
    )
  if not isinstance(frozen, int) or isinstance(frozen, bool) or not 0 <= frozen <= length:
    raise ObservationError(f"'prefix_frozen' must be an int in [0, {length}], got {frozen!r}")
  return PrefixRequest(a.astype(np.float32, copy=False), mode, frozen)


def soft_weights(length: int, frozen: int, horizon: int) -> np.ndarray:
  """float32 [horizon]: 1 for i < frozen, RTC's exponential decay for frozen <= i < length, 0
  after."""
  i = np.arange(horizon, dtype=np.float64)
  c = (length - i) / (length - frozen + 1)
  w = np.where(i < frozen, 1.0, c * np.expm1(c) / np.expm1(1.0))
  return np.where(i < length, w, 0.0).astype(np.float32)


def weights(spec: PrefixRequest, horizon: int) -> np.ndarray:
  """float32 [horizon]: the sampler's per-position weights (hard: 1 on the prefix, 0 after)."""
  length = len(spec.actions)
  if spec.mode == "hard":
    return (np.arange(horizon) < length).astype(np.float32)
  return soft_weights(length, spec.frozen, horizon)


def clean_weights(spec: PrefixRequest, horizon: int) -> np.ndarray:
  """float32 [horizon]: a training-time-RTC policy's kept positions, 1 on the actions that will
  surely execute (hard: the prefix; soft: its first `frozen`), 0 after."""
  return (np.arange(horizon) < spec.frozen).astype(np.float32)


def padded(normalized_PxD: np.ndarray, horizon: int) -> np.ndarray:
  """float32 [horizon, D]: the normalized prefix, zeros after it."""
  out = np.zeros((horizon, normalized_PxD.shape[1]), np.float32)
  out[: len(normalized_PxD)] = normalized_PxD
  return out
