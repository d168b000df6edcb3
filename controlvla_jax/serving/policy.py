"""The serving policy: a checked request in, a Chunk (actions and absolute targets) out.

One chain of typed steps (serving/request.py's types, serving/transforms.py's steps):
`request` checks a decoded map into a Request and `model_input` runs the input transforms into a
ModelInput (both NumPy/OpenCV, safe from any thread); `infer_many` (text embedding with its
cache, the jitted sampler, the output transforms) must stay on one thread. It serves several
ModelInputs with one jitted call per prefix mode over a padded batch (serving/sampler.py).
`prepare(observation map)` is the same input chain for callers in this process.
"""

from __future__ import annotations

import collections
import hashlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from flax import nnx

from controlvla_jax.data.actions import SPACES
from controlvla_jax.data.normalize import NormStats, Stats
from controlvla_jax.models.config import PolicyConfig
from controlvla_jax.serving import prefix as prefix_lib, sampler, transforms, validate
from controlvla_jax.serving.request import (
  Chunk,
  ModelInput,
  PrefixRequest,
  Request,
  RobotObservation,
)

EmbedFn = Callable[[list[str]], np.ndarray]  # N instructions -> float32 [N, D_t]


def identity_norm_stats(cfg: PolicyConfig) -> NormStats:
  """Statistics that leave proprio and actions as they are (for a randomly initialized policy)."""

  def stats(d: int) -> Stats:
    return Stats(
      mean=np.zeros(d),
      std=np.ones(d),
      q01=-np.ones(d),
      q99=np.ones(d),
      min=-np.ones(d),
      max=np.ones(d),
    )

  space = {d: name for name, d in SPACES.items()}[cfg.action_dim]
  return NormStats(
    actions=stats(cfg.action_dim), proprio=stats(cfg.proprio_dim), action_space=space
  )


def hash_embedder(text_dim: int) -> EmbedFn:
  """A deterministic stand-in text encoder: a unit vector seeded by the string's SHA-256.

  Same string, same vector, across processes; it carries no meaning, so it only suits randomly
  initialized policies and tests.
  """

  def embed(texts: list[str]) -> np.ndarray:
    rows = []
    for text in texts:
      seed = int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:16], "little")
      v = np.random.default_rng(seed).standard_normal(text_dim)
      rows.append(v / np.linalg.norm(v))
    return np.stack(rows).astype(np.float32)

  return embed


class ServingPolicy:
  """Wraps a policy module for inference on raw observations, one or a batch at a time.

  Args:
    cfg: the policy's config (shapes, horizons, image size).
    model: the `ControlVLAPolicy` (nnx.Module); its state is split off once and jitted over.
    norm_stats: statistics of the training data (proprio in, actions out).
    embed_fn: instruction list -> float32 [N, D_t]; results are cached per instruction.
    crop_scale: the training data's `crop_scale`: frames get the pipeline's evaluation transform
      (resize to the model's size, then that centred crop), so serving crops as training did.
    cache_size: instructions whose embedding is kept (least recently used ones are dropped).
    model_name: the metadata's "model"; the config's name by default.
    proprio: the training data's proprio representation (data/actions.PROPRIO). Robots always
      send absolute poses; for "relative" they also send `proprio_start`, the episode's first pose,
      and the server computes the model's proprio from both as the pipeline does.
    frame_stride: the training data's `frame_stride`: the robot sends frames that far apart, and
      each action of a reply covers that many control steps (the metadata tells the client).
    batch_sizes: the batch sizes compiled at warm-up; `infer_many` pads a group to the next one.
    compute_dtype: serve in this compute dtype ("float32" or "bfloat16") instead of the one the
      policy trained in (same parameters; the metadata says which is served).
    jpeg_quality: the training data's `serve_jpeg_quality`: 1-100 JPEG-encodes every frame at
      that quality and decodes it as the pipeline decodes a dataset's frames, before the
      transform; 0 serves the frames as sent.
    crop_left, interpolation: the training data's `image_crop_left` and `resize_interpolation`
      (frames.geometry): the evaluation transform crops and resizes as the pipeline's did.
    rtc_max_delay: the run's `train.rtc_max_delay`: > 0 is a policy trained with training-time
      real-time chunking, whose prefixes are kept clean, without guidance (serving/prefix.py);
      the metadata's `prefix_conditioning` says which kind is served.
  """

  def __init__(
    self,
    cfg: PolicyConfig,
    model: nnx.Module,
    norm_stats: NormStats,
    embed_fn: EmbedFn,
    *,
    crop_scale: float,
    cache_size: int = 1024,
    model_name: str | None = None,
    proprio: str = "absolute",
    frame_stride: int = 1,
    compute_dtype: str | None = None,
    batch_sizes: Sequence[int] = (1,),
    jpeg_quality: int = 0,
    crop_left: float = 0.0,
    interpolation: str = "area",
    rtc_max_delay: int = 0,
  ):
    if compute_dtype and compute_dtype != cfg.compute_dtype:
      from controlvla_jax.models.policy import with_compute_dtype

      model = with_compute_dtype(model, compute_dtype)
      cfg = model.cfg
    self.proprio, self.frame_stride = proprio, int(frame_stride)
    self.pose_dim = SPACES[norm_stats.action_space]  # what the robot sends per frame
    per_step = (cfg.action_horizon, cfg.action_dim)  # data.action_stats="per_step"
    for name, stats, shapes in (
      ("actions", norm_stats.actions, [(cfg.action_dim,), per_step]),
      ("proprio", norm_stats.proprio, [(cfg.proprio_dim,)]),
    ):
      if np.shape(stats.mean) not in shapes:
        raise ValueError(
          f"{name} statistics have shape {np.shape(stats.mean)}, the config "
          + " or ".join(map(str, shapes))
        )
    self.cfg, self.norm_stats, self.model_name = cfg, norm_stats, model_name or cfg.name
    self._embed_fn, self._cache_size, self.crop_scale = embed_fn, cache_size, crop_scale
    self.jpeg_quality, self.rtc_max_delay = int(jpeg_quality), int(rtc_max_delay)
    self.input_transforms = transforms.InputTransforms(
      norm_stats,
      proprio,
      cfg.vision.image_size,
      crop_scale,
      self.jpeg_quality,
      cfg.action_horizon,
      crop_left=crop_left,
      interpolation=interpolation,
      clean_prefix=self.rtc_max_delay > 0,
    )
    self.output_transforms = transforms.OutputTransforms(norm_stats)
    self._embeddings: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
    self._sampler = sampler.BatchSampler(model, batch_sizes)
    self.batch_sizes = self._sampler.batch_sizes

  @property
  def state(self) -> nnx.State:
    """The served model's state (parameters and all)."""
    return self._sampler.state

  @property
  def metadata(self) -> dict[str, Any]:
    """What the server sends on connect (the wire format's metadata message)."""
    s = self.cfg.vision.image_size
    return {
      "obs_horizon": self.cfg.obs_horizon,
      "action_horizon": self.cfg.action_horizon,
      "action_dim": self.cfg.action_dim,
      "image_size": [s, s],
      "proprio_dim": self.pose_dim,
      "proprio": self.proprio,
      "frame_stride": self.frame_stride,
      "num_objects": self.cfg.num_objects,
      "uses_object_branch": self.cfg.object_branch,
      "model": self.model_name,
      "action_space": self.norm_stats.action_space,
      "compute_dtype": self.cfg.compute_dtype,
      "action_head": self.cfg.head,
      "sampling_steps": (
        self.cfg.flow.euler_steps if self.cfg.head == "flow" else self.cfg.diffusion.inference_steps
      ),
      "jpeg_quality": self.jpeg_quality,
      # "inference": a prefix is steered by guidance (soft) or inpainting (hard); "training":
      # the policy was trained to continue clean prefixes of up to rtc_max_delay actions
      "prefix_conditioning": "training" if self.rtc_max_delay else "inference",
      "rtc_max_delay": self.rtc_max_delay,
    }

  def request(self, message: Any, draw_seed: Callable[[], int]) -> Request:
    """A decoded request map, checked (validate.request; thread-safe)."""
    return validate.request(
      message, self.cfg, draw_seed, self.pose_dim, needs_start=self.proprio == "relative"
    )

  def model_input(
    self, observation: RobotObservation, prefix: PrefixRequest | None = None
  ) -> ModelInput:
    """The input transforms (serving/transforms.py; thread-safe). A prompted observation needs
    its masks first (`RobotObservation.with_masks`)."""
    return self.input_transforms(observation, prefix)

  def prepare(self, observation: Any, prefix: PrefixRequest | None = None) -> ModelInput:
    """An observation map (the wire's `observation`) checked and transformed, for callers in this
    process (thread-safe; raises ObservationError)."""
    obs = validate.observation(
      observation, self.cfg, self.pose_dim, needs_start=self.proprio == "relative"
    )
    return self.model_input(obs, prefix)

  def _embed(self, instruction: str) -> np.ndarray:
    if instruction in self._embeddings:
      self._embeddings.move_to_end(instruction)
      return self._embeddings[instruction]
    emb = np.asarray(self._embed_fn([instruction]), np.float32)
    if emb.shape != (1, self.cfg.text_dim):
      raise RuntimeError(f"embed_fn returned shape {emb.shape}, expected (1, {self.cfg.text_dim})")
    self._embeddings[instruction] = emb
    if len(self._embeddings) > self._cache_size:
      self._embeddings.popitem(last=False)
    return emb

  def infer(self, inputs: ModelInput, seed: int) -> tuple[np.ndarray, float]:
    """Samples one chunk for a `prepare`d observation (call from one thread only).

    Returns:
      actions float32 [T_a, D_a] (unnormalized), and the jitted call's wall time in ms.
    """
    chunk = self.infer_many([inputs], [seed])[0]
    return chunk.actions, chunk.infer_ms

  def infer_many(self, inputs: Sequence[ModelInput], seeds: Sequence[int]) -> list[Chunk]:
    """A Chunk for each ModelInput: one jitted call per prefix mode (and per largest batch size),
    padded to a compiled batch size, then the output transforms (call from one thread only).

    Returns:
      per request, in order: its actions and targets, the wall time in ms of the call that served
      it, and how many requests that call served.
    """
    out: list[Any] = [None] * len(inputs)
    largest = self.batch_sizes[-1]
    for mode in sampler.MODES:
      group = [i for i, x in enumerate(inputs) if x.prefix_mode == mode]
      for part in (group[lo : lo + largest] for lo in range(0, len(group), largest)):
        text = np.concatenate([self._embed(inputs[i].instruction) for i in part])
        normalized, infer_ms = self._sampler(
          [inputs[i] for i in part], text, [seeds[i] for i in part], mode
        )
        for i, a in zip(part, normalized, strict=True):
          out[i] = Chunk(*self.output_transforms(inputs[i], a), infer_ms=infer_ms, batch=len(part))
    return out

  def warmup(self, instruction: str = "", prefix_modes: Sequence[str] | None = None) -> float:
    """Compiles the sampler, for every batch size and prefix mode, on a fake observation
    (embedding `instruction`); returns seconds.

    Args:
      prefix_modes: the prefix modes to compile for besides requests without a prefix; None is
        every mode of the wire (a robot may send any), () none (an evaluation whose client
        never sends a prefix: a third of the tracing). A mode left out compiles at its first
        request.
    """
    start = time.perf_counter()
    fake = self.cfg.fake_obs()
    pose = np.zeros((self.cfg.obs_horizon, self.pose_dim), np.float32)
    if self.pose_dim == 10:
      pose[:, [3, 7]] = 1.0  # the identity rotation's 6-D form
    obs = {"image": fake.image[0], "proprio": pose, "instruction": instruction}
    if self.proprio == "relative":
      obs["proprio_start"] = pose[0]
    if fake.object_masks is not None:
      obs["object_masks"] = fake.object_masks[0]
    horizon, dim = self.cfg.action_horizon, self.cfg.action_dim
    prefix = self.norm_stats.unnormalize_actions(np.zeros((horizon // 2, dim), np.float32))
    modes = prefix_lib.MODES if prefix_modes is None else tuple(prefix_modes)
    unknown = set(modes) - set(prefix_lib.MODES)
    if unknown:
      raise ValueError(f"unknown prefix modes {sorted(unknown)}; known: {prefix_lib.MODES}")
    for mode in (None, *modes):  # the wire's modes (a clean policy serves both so)
      spec = None if mode is None else PrefixRequest(prefix, mode, len(prefix))
      inputs = self.prepare(obs, spec)
      for size in self.batch_sizes:
        self.infer_many([inputs] * size, [0] * size)
    return time.perf_counter() - start


def from_run(
  run_dir: str,
  compute_dtype: str | None = None,
  batch_sizes: Sequence[int] = (1,),
  step: int | None = None,
  jpeg_quality: int | None = None,
) -> tuple[ServingPolicy, str]:
  """The newest (or `step`'s) policy of a training run, with its statistics, text encoder and
  crop (served in `compute_dtype`, or in the one it trained in; compiled for `batch_sizes`;
  frames JPEG round-tripped at `jpeg_quality`, or at the run's `data.serve_jpeg_quality`).

  Returns:
    (the ServingPolicy, not yet warmed up; the run's task instruction, to warm up with).
  """
  from controlvla_jax.text.embedder import TextEmbedder
  from controlvla_jax.training import checkpoints

  cfg, model, norm_stats, step = checkpoints.load_policy(run_dir, step)
  run, _ = checkpoints.read_run_config(run_dir)
  embedder = TextEmbedder(run.data.text_encoder, run.data.text_cache_dir)
  policy = ServingPolicy(
    cfg,
    model,
    norm_stats,
    embedder,
    crop_scale=run.data.crop_scale,
    model_name=f"{cfg.name}@{step}",
    proprio=run.data.proprio,
    frame_stride=run.data.frame_stride,
    compute_dtype=compute_dtype,
    batch_sizes=batch_sizes,
    jpeg_quality=run.data.serve_jpeg_quality if jpeg_quality is None else jpeg_quality,
    crop_left=run.data.image_crop_left,
    interpolation=run.data.resize_interpolation,
    rtc_max_delay=run.train.rtc_max_delay,
  )
  return policy, run.task
