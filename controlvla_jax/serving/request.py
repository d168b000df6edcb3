"""The serving chain's types: one request, from what the robot sent to the chunk it gets back.

  Request (RobotObservation, seed, PrefixRequest)   the wire's map, checked (validate.request)
    -> ModelInput                                   input transforms (transforms.InputTransforms)
    -> Chunk                                        the sampler, then output transforms

Shapes use types.py's letters; S is the model's image side. Nothing here has a batch axis: the
sampler stacks ModelInputs into one `types.Observation` [B, ...] per call. NumPy only, and a leaf
of the serving package (the errors live here so that every module can raise them).
"""

from __future__ import annotations

import dataclasses

import numpy as np


class ObservationError(ValueError):
  """An observation the policy cannot take: the message says what to send instead."""


class RequestError(ValueError):
  """A request of the wrong form (not a map, unknown keys, a bad seed)."""


@dataclasses.dataclass(frozen=True)
class PrefixRequest:
  """A request's `action_prefix` (serving/prefix.py), checked."""

  actions: np.ndarray  # float32 [P, D_a], unnormalized, as sent (0 < P < T_a)
  mode: str  # "hard" or "soft"
  frozen: int  # soft: positions held with weight 1 (0 <= frozen <= P); hard: P


@dataclasses.dataclass(frozen=True)
class RobotObservation:
  """The request's `observation`, checked against the policy (validate.observation).

  Attributes:
    image: uint8 [T_o, H, W, 3], raw camera frames, oldest first; any H, W.
    pose: float32 [T_o, D_p], the robot's absolute poses, unnormalized; the query pose last.
    instruction: the task in words.
    pose_start: float32 [D_p], the episode's first pose; only for a relative-proprio policy.
    object_masks: uint8 [T_o, N, H, W] in {0, 1}, the image's H, W; None without an object
      branch, or for a prompted request until its tracker has made them (`with_masks`).
    object_prompt: N object names that the server's tracker turns into masks, or None.
    episode_start: with `object_prompt`: this request starts a new episode.
  """

  image: np.ndarray
  pose: np.ndarray
  instruction: str
  pose_start: np.ndarray | None = None
  object_masks: np.ndarray | None = None
  object_prompt: tuple[str, ...] | None = None
  episode_start: bool = False

  @property
  def needs_masks(self) -> bool:
    """A prompted observation whose masks the tracker has not made yet."""
    return self.object_prompt is not None and self.object_masks is None

  def with_masks(self, masks_TxNxHxW: np.ndarray) -> RobotObservation:
    """The observation completed with its tracker's uint8 [T_o, N, H, W] masks."""
    want = (len(self.image), len(self.object_prompt or ()), *self.image.shape[1:3])
    if np.shape(masks_TxNxHxW) != want:
      raise RuntimeError(f"the tracker gave masks of shape {np.shape(masks_TxNxHxW)}, want {want}")
    return dataclasses.replace(self, object_masks=masks_TxNxHxW)


@dataclasses.dataclass(frozen=True)
class Request:
  """One inference request: the observation, the sampler's seed and the optional prefix."""

  observation: RobotObservation
  seed: int  # in [0, 2**32); drawn by the server where the request has none
  prefix: PrefixRequest | None = None


@dataclasses.dataclass(frozen=True)
class PrefixInputs:
  """The sampler's prefix inputs (models/diffusion.Prefix for one request) and its mode."""

  mode: str  # "hard", "soft" or "clean" (a training-time-RTC policy's: serving/prefix.py)
  actions: np.ndarray  # float32 [T_a, D_a], normalized, zeros after the prefix
  weights: np.ndarray  # float32 [T_a], per position (prefix.weights)


@dataclasses.dataclass(frozen=True)
class ModelInput:
  """One request ready for the sampler: types.Observation's fields without the batch axis (the
  instruction still as text: the policy thread embeds it, with its cache), and what the output
  transforms need.

  Attributes:
    image: uint8 [T_o, S, S, 3], the pipeline's evaluation transform of the frames.
    proprio: float32 [T_o, D_p'], the model's proprio representation, normalized.
    instruction: the task in words.
    object_masks: uint8 [T_o, N, S, S], transformed with the frames; None without an object
      branch.
    prefix: the normalized prefix, or None (a plain request, sampled as ever).
    query_pose: float64 [D_p], the request's latest pose as sent: the targets compose with it.
  """

  image: np.ndarray
  proprio: np.ndarray
  instruction: str
  object_masks: np.ndarray | None
  prefix: PrefixInputs | None
  query_pose: np.ndarray

  @property
  def prefix_mode(self) -> str | None:
    return None if self.prefix is None else self.prefix.mode


@dataclasses.dataclass(frozen=True)
class Chunk:
  """A reply's actions (output transforms of the sampler's chunk) and how they were computed.

  Attributes:
    actions: float32 [T_a, D_a], unnormalized, in the training data's action space.
    targets: float32 [T_a, D_a], the actions composed with the query pose (absolute poses for
      relative_10d; the actions themselves for droid_7d).
    infer_ms: the wall time of the jitted call that served it.
    batch: how many requests that call served.
  """

  actions: np.ndarray
  targets: np.ndarray
  infer_ms: float
  batch: int
