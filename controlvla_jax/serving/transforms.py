"""The serving chain's named transforms, around the one jitted sampler (openpi's policy shape):

  bytes --wire.unpack--> map --validate.request--> Request          (thread pool)
    [a prompted observation: its connection's tracker makes the masks (policy thread)]
  InputTransforms, step by step:
    proprio_from_poses  absolute poses (+ proprio_start) -> the model's proprio representation
    normalize_proprio   -> normalized proprio
    model_frames        the frames JPEG-encoded at the training frames' quality and decoded as
                        the pipeline decodes them (at a reduced scale where a frame is twice the
                        model's side or more), then the evaluation transform of frames and masks
                        (left crop, resize, centred crop): the object inputs
    prefix_inputs       the action prefix normalized, padded to T_a, weighted per position
  -> ModelInput --(policy thread: text embedding, sampler.BatchSampler)--> normalized chunk
  OutputTransforms:
    unnormalize         -> the reply's `actions`
    compose_targets     the actions composed with the query pose -> the reply's `targets`

Each step calls the function the data pipeline uses for the same job, so a served observation is
one the policy trained on: data/actions.model_proprio (windows.py), NormStats (batches.py),
data/frames' JPEG decode and evaluation transform with the run's geometry (stages.FrameStage).
NumPy + OpenCV only and thread-safe.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from controlvla_jax.data import actions as actions_lib, frames
from controlvla_jax.data.normalize import NormStats
from controlvla_jax.serving import prefix as prefix_lib
from controlvla_jax.serving.request import ModelInput, PrefixInputs, PrefixRequest, RobotObservation


def proprio_from_poses(obs: RobotObservation, representation: str) -> np.ndarray:
  """[T_o, D_p'] the model's proprio from the absolute poses (data/actions.PROPRIO), unnormalized."""
  return actions_lib.model_proprio(obs.pose, obs.pose_start, representation)


def normalize_proprio(proprio_TxD: np.ndarray, stats: NormStats) -> np.ndarray:
  return stats.normalize_proprio(proprio_TxD)


def model_frames(
  obs: RobotObservation,
  size: int,
  crop_scale: float,
  jpeg_quality: int,
  *,
  crop_left: float = 0.0,
  interpolation: str = "area",
) -> tuple[np.ndarray, np.ndarray | None]:
  """(uint8 [T_o, S, S, 3], uint8 [T_o, N, S, S] or None): the frames as the pipeline's frames
  come out of it in evaluation (stages.FrameStage without augmentation), and the masks mapped to
  the same view. `crop_left`, `interpolation`: the run's data.image_crop_left and
  data.resize_interpolation (frames.geometry)."""
  if obs.needs_masks:
    raise RuntimeError("a prompted observation reached the input transforms before its tracker")
  image = obs.image
  if jpeg_quality:  # as a dataset's frames: JPEG bytes, decoded by the pipeline's decoder
    image = [frames.decode(frames.jpeg_encode(f, jpeg_quality), size) for f in image]
  return frames.eval_transform(
    image, obs.object_masks, size, crop_scale, crop_left=crop_left, interpolation=interpolation
  )


def prefix_inputs(
  spec: PrefixRequest | None, stats: NormStats, horizon: int, clean: bool = False
) -> PrefixInputs | None:
  """The sampler's prefix inputs: normalized (in the reply's own units before), zeros after it;
  with `clean` (a training-time-RTC policy) in mode "clean", whatever the request's mode."""
  if spec is None:
    return None
  return PrefixInputs(
    "clean" if clean else spec.mode,
    prefix_lib.padded(stats.normalize_actions(spec.actions), horizon),
    prefix_lib.clean_weights(spec, horizon) if clean else prefix_lib.weights(spec, horizon),
  )


@dataclasses.dataclass(frozen=True)
class InputTransforms:
  """A checked observation (and prefix) -> the sampler's ModelInput, by the steps above."""

  stats: NormStats
  proprio: str  # the training data's proprio representation ("absolute" or "relative")
  image_size: int  # S
  crop_scale: float  # the training data's crop_scale
  jpeg_quality: int  # the training data's serve_jpeg_quality; 0: frames as sent
  action_horizon: int  # T_a
  crop_left: float = 0.0  # the training data's image_crop_left
  interpolation: str = "area"  # the training data's resize_interpolation
  clean_prefix: bool = False  # a training-time-RTC policy: prefixes kept clean (prefix.py)

  def __call__(self, obs: RobotObservation, prefix: PrefixRequest | None = None) -> ModelInput:
    image, masks = model_frames(
      obs,
      self.image_size,
      self.crop_scale,
      self.jpeg_quality,
      crop_left=self.crop_left,
      interpolation=self.interpolation,
    )
    return ModelInput(
      image=image,
      proprio=normalize_proprio(proprio_from_poses(obs, self.proprio), self.stats),
      instruction=obs.instruction,
      object_masks=masks,
      prefix=prefix_inputs(prefix, self.stats, self.action_horizon, self.clean_prefix),
      query_pose=np.asarray(obs.pose[-1], np.float64),
    )


def unnormalize(normalized_TxD: np.ndarray, stats: NormStats) -> np.ndarray:
  return stats.unnormalize_actions(normalized_TxD)


def compose_targets(query_pose: np.ndarray, actions_TxD: np.ndarray, space: str) -> np.ndarray:
  """float32 [T_a, D_a]: each action composed with the query pose (actions.absolute_targets)."""
  return actions_lib.absolute_targets(query_pose, actions_TxD, space)


@dataclasses.dataclass(frozen=True)
class OutputTransforms:
  """The sampler's normalized chunk -> (actions, targets), float32 [T_a, D_a] each."""

  stats: NormStats

  def __call__(self, inputs: ModelInput, normalized_TxD: np.ndarray):
    if not np.isfinite(normalized_TxD).all():
      raise RuntimeError("the policy produced non-finite actions")
    actions = unnormalize(normalized_TxD, self.stats)
    return actions, compose_targets(inputs.query_pose, actions, self.stats.action_space)
