"""The chain's first transform: a decoded request map checked against the policy, as a typed
`request.Request` (NumPy only; raises RequestError or ObservationError with what to send
instead)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from controlvla_jax.models.config import PolicyConfig
from controlvla_jax.serving import prefix as prefix_lib
from controlvla_jax.serving.request import (
  ObservationError,
  Request,
  RequestError,
  RobotObservation,
)

MAX_INSTRUCTION_CHARS = 2048
MAX_OBJECT_NAME_CHARS = 256
__all__ = ["ObservationError", "RequestError", "observation", "request"]


def request(
  message: Any,
  cfg: PolicyConfig,
  draw_seed: Callable[[], int],
  pose_dim: int | None = None,
  needs_start: bool = False,
) -> Request:
  """`{"observation": ..., "seed": ..., prefix fields}` as a Request; `draw_seed()` gives the
  seed of a request without one. `pose_dim` and `needs_start` as in `observation`."""
  if (
    not isinstance(message, dict)
    or "observation" not in message
    or not set(message) <= {"observation", "seed", *prefix_lib.KEYS}
  ):
    keys = sorted(map(str, message)) if isinstance(message, dict) else type(message).__name__
    raise RequestError(
      f"a request is a map of 'observation' and the optional 'seed', "
      f"{', '.join(map(repr, prefix_lib.KEYS))}; got {keys}"
    )
  seed = message.get("seed")
  if seed is None:
    seed = draw_seed()
  elif not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**32:
    raise RequestError(f"'seed' must be an int in [0, 2**32), got {seed!r}")
  prefix = prefix_lib.parse(message, cfg.action_horizon, cfg.action_dim)
  return Request(observation(message["observation"], cfg, pose_dim, needs_start), seed, prefix)


def _array(obs: dict, key: str, dtype: type, shape: tuple[int | None, ...]) -> np.ndarray:
  """obs[key] as a native-order array of `dtype` with dims matching `shape` (None: any >= 1)."""
  a = obs[key]
  want = "[" + ", ".join("*" if d is None else str(d) for d in shape) + "]"
  if not isinstance(a, np.ndarray):
    raise ObservationError(f"observation['{key}'] must be an array map, got {type(a).__name__}")
  if a.dtype.newbyteorder("=") != np.dtype(dtype):  # either byte order will do
    raise ObservationError(
      f"observation['{key}'] must be {np.dtype(dtype).str} {want}, got {a.dtype.str}"
    )
  if (
    a.ndim != len(shape)
    or any(d is not None and n != d for n, d in zip(a.shape, shape, strict=True))
    or min(a.shape, default=1) < 1
  ):
    raise ObservationError(f"observation['{key}'] must have shape {want}, got {list(a.shape)}")
  return a.astype(dtype, copy=False)


def observation(
  obs: Any, cfg: PolicyConfig, pose_dim: int | None = None, needs_start: bool = False
) -> RobotObservation:
  """The observation map as a RobotObservation if it fits `cfg`; raises ObservationError otherwise.

  Expects {"image": uint8 [T_o, H, W, 3], "proprio": float32 [T_o, D_p], "instruction": str,
  "object_masks": uint8 [T_o, N, H, W] with values in {0, 1}, only with an object branch}. With
  an object branch, "object_prompt" (N object names) and optionally "episode_start" (bool) may
  come instead of "object_masks": the server's tracker then makes the masks. `pose_dim` is D_p
  (the config's proprio_dim by default); with `needs_start`, "proprio_start" float32 [D_p] (the
  episode's first pose) is required too.
  """
  pose_dim = cfg.proprio_dim if pose_dim is None else pose_dim
  if not isinstance(obs, dict):
    raise ObservationError(f"'observation' must be a map, got {type(obs).__name__}")
  required, optional = (
    {"image", "proprio", "instruction"} | ({"proprio_start"} if needs_start else set()),
    set(),
  )
  prompted = cfg.object_branch and "object_prompt" in obs and "object_masks" not in obs
  if prompted:
    required.add("object_prompt")
    optional.add("episode_start")
  elif cfg.object_branch:
    required.add("object_masks")
  if not required <= set(obs) <= required | optional:
    missing, extra = sorted(required - set(obs)), sorted(set(map(str, obs)) - required - optional)
    hint = ""
    if not cfg.object_branch and {"object_masks", "object_prompt"} & set(extra):
      hint = " (this policy has no object branch)"
    elif {"object_masks", "object_prompt"} <= set(obs):
      hint = " (send object_masks or object_prompt, not both)"
    elif "episode_start" in extra:
      hint = " (episode_start goes with object_prompt)"
    raise ObservationError(
      f"observation keys must be {sorted(required)}; missing {missing}, unexpected {extra}{hint}"
    )
  t = cfg.obs_horizon
  image = _array(obs, "image", np.uint8, (t, None, None, 3))
  proprio = _array(obs, "proprio", np.float32, (t, pose_dim))
  if not np.isfinite(proprio).all():
    raise ObservationError("observation['proprio'] holds NaN or infinite values")
  start = None
  if needs_start:
    start = _array(obs, "proprio_start", np.float32, (pose_dim,))
    if not np.isfinite(start).all():
      raise ObservationError("observation['proprio_start'] holds NaN or infinite values")
  instruction = obs["instruction"]
  if not isinstance(instruction, str) or len(instruction) > MAX_INSTRUCTION_CHARS:
    raise ObservationError(
      f"observation['instruction'] must be a str of at most {MAX_INSTRUCTION_CHARS} characters"
    )
  masks, prompt, episode_start = None, None, False
  if cfg.object_branch and not prompted:
    h, w = image.shape[1:3]
    masks = _array(obs, "object_masks", np.uint8, (t, cfg.objects.num_objects, h, w))
    if masks.max() > 1:
      raise ObservationError("observation['object_masks'] must hold 0 and 1 only (not 0 and 255)")
  elif prompted:
    prompt = _prompt(obs["object_prompt"], cfg.objects.num_objects)
    episode_start = obs.get("episode_start", False)
    if not isinstance(episode_start, bool):
      raise ObservationError("observation['episode_start'] must be true or false")
  return RobotObservation(image, proprio, instruction, start, masks, prompt, episode_start)


def _prompt(prompt: Any, n: int) -> tuple[str, ...]:
  """N object names: non-empty str without '.' (the detector's separator), in channel order."""
  if not (
    isinstance(prompt, list)
    and len(prompt) == n
    and all(
      isinstance(p, str) and p.strip() and "." not in p and len(p) <= MAX_OBJECT_NAME_CHARS
      for p in prompt
    )
  ):
    raise ObservationError(
      f"observation['object_prompt'] must be a list of {n} object names (one per mask channel, "
      f"non-empty str of at most {MAX_OBJECT_NAME_CHARS} characters without '.')"
    )
  return tuple(prompt)
