"""The serving policy: a raw NumPy observation in, an unnormalized action chunk out.

`prepare` (validation, the data pipeline's evaluation transform of the frames, proprio
normalization) is NumPy/OpenCV and safe to call from any thread; `infer` (text embedding with its
cache, the jitted sampler) must stay on one thread.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from flax import nnx

from controlvla_jax import types
from controlvla_jax.data import frames
from controlvla_jax.data.actions import SPACES, absolute_targets, model_proprio
from controlvla_jax.data.normalize import NormStats, Stats
from controlvla_jax.models.config import PolicyConfig
from controlvla_jax.serving import validate

EmbedFn = Callable[[list[str]], np.ndarray]  # N instructions -> float32 [N, D_t]


def identity_norm_stats(cfg: PolicyConfig) -> NormStats:
  """Statistics that leave proprio and actions as they are (for a randomly initialized policy)."""
  def stats(d: int) -> Stats:
    return Stats(mean=np.zeros(d), std=np.ones(d), q01=-np.ones(d), q99=np.ones(d),
                 min=-np.ones(d), max=np.ones(d))
  space = {d: name for name, d in SPACES.items()}[cfg.action_dim]
  return NormStats(actions=stats(cfg.action_dim), proprio=stats(cfg.proprio_dim), action_space=space)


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


def _sample(graphdef: nnx.GraphDef, state: nnx.State, obs: types.Observation,
            seed: jax.Array) -> jax.Array:
  return nnx.merge(graphdef, state).sample_actions(obs, jax.random.key(seed))


class ServingPolicy:
  """Wraps a policy module for batch-1 inference on raw observations.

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
  """

  def __init__(self, cfg: PolicyConfig, model: nnx.Module, norm_stats: NormStats,
               embed_fn: EmbedFn, *, crop_scale: float, cache_size: int = 1024,
               model_name: str | None = None, proprio: str = "absolute", frame_stride: int = 1):
    self.proprio, self.frame_stride = proprio, int(frame_stride)
    self.pose_dim = SPACES[norm_stats.action_space]  # what the robot sends per frame
    for name, stats, dim in (("actions", norm_stats.actions, cfg.action_dim),
                             ("proprio", norm_stats.proprio, cfg.proprio_dim)):
      if np.shape(stats.mean) != (dim,):
        raise ValueError(f"{name} statistics have shape {np.shape(stats.mean)}, the config {dim}")
    self.cfg, self.norm_stats, self.model_name = cfg, norm_stats, model_name or cfg.name
    self._embed_fn, self._cache_size, self.crop_scale = embed_fn, cache_size, crop_scale
    self._embeddings: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
    graphdef, self._state = nnx.split(model)
    self._sample = jax.jit(functools.partial(_sample, graphdef))

  @property
  def metadata(self) -> dict[str, Any]:
    """What the server sends on connect (the wire format's metadata message)."""
    s = self.cfg.vision.image_size
    return {"obs_horizon": self.cfg.obs_horizon, "action_horizon": self.cfg.action_horizon,
            "action_dim": self.cfg.action_dim, "image_size": [s, s],
            "proprio_dim": self.pose_dim, "proprio": self.proprio,
            "frame_stride": self.frame_stride, "num_objects": self.cfg.num_objects,
            "uses_object_branch": self.cfg.object_branch, "model": self.model_name,
            "action_space": self.norm_stats.action_space}

  def prepare(self, observation: Any) -> dict[str, Any]:
    """Validates, resizes and normalizes one observation (thread-safe; raises ObservationError)."""
    obs = validate.check_observation(observation, self.cfg, self.pose_dim,
                                     needs_start=self.proprio == "relative")
    proprio = self.norm_stats.normalize_proprio(
        model_proprio(obs["proprio"], obs.get("proprio_start"), self.proprio))
    current = np.asarray(obs["proprio"][-1], np.float64)  # the query pose, for `targets`
    if "object_prompt" in obs:  # the frames wait for their masks (`with_masks`)
      return {"raw_image": obs["image"], "proprio": proprio, "instruction": obs["instruction"],
              "object_prompt": obs["object_prompt"], "episode_start": obs["episode_start"],
              "current_pose": current}
    image, masks = frames.eval_transform(obs["image"], obs.get("object_masks"),
                                         self.cfg.vision.image_size, self.crop_scale)
    return {"image": image, "proprio": proprio, "object_masks": masks,
            "instruction": obs["instruction"], "current_pose": current}

  def with_masks(self, prepared: dict[str, Any], masks: np.ndarray) -> dict[str, Any]:
    """A prompted `prepare` result completed with the tracker's uint8 [T_o, N, H, W] masks."""
    image = prepared["raw_image"]
    want = (len(image), self.cfg.objects.num_objects, *image.shape[1:3])
    if np.shape(masks) != want:
      raise RuntimeError(f"the tracker gave masks of shape {np.shape(masks)}, expected {want}")
    image, masks = frames.eval_transform(image, masks, self.cfg.vision.image_size,
                                         self.crop_scale)
    return {"image": image, "proprio": prepared["proprio"], "object_masks": masks,
            "instruction": prepared["instruction"], "current_pose": prepared["current_pose"]}

  def targets(self, prepared: dict[str, Any], actions: np.ndarray) -> np.ndarray:
    """`infer`'s chunk as absolute targets composed with the query pose (actions.absolute_targets)."""
    return absolute_targets(prepared["current_pose"], actions, self.norm_stats.action_space)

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

  def infer(self, prepared: dict[str, Any], seed: int) -> tuple[np.ndarray, float]:
    """Samples one chunk for a `prepare`d observation (call from one thread only).

    Returns:
      actions float32 [T_a, D_a] (unnormalized), and the jitted call's wall time in ms.
    """
    masks = prepared["object_masks"]
    obs = types.Observation(
        image=prepared["image"][None], proprio=prepared["proprio"][None],
        text_embedding=self._embed(prepared["instruction"]),
        object_masks=None if masks is None else masks[None])
    start = time.perf_counter()
    actions = np.asarray(self._sample(self._state, obs, np.uint32(seed)))
    infer_ms = (time.perf_counter() - start) * 1e3
    if not np.isfinite(actions).all():
      raise RuntimeError("the policy produced non-finite actions")
    return self.norm_stats.unnormalize_actions(actions[0]), infer_ms

  def warmup(self, instruction: str = "") -> float:
    """Compiles the sampler on a fake observation (embedding `instruction`); returns seconds."""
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
    self.infer(self.prepare(obs), seed=0)
    return time.perf_counter() - start


def from_run(run_dir: str) -> tuple[ServingPolicy, str]:
  """The newest policy of a training run, with its statistics, text encoder and crop.

  Returns:
    (the ServingPolicy, not yet warmed up; the run's task instruction, to warm up with).
  """
  from controlvla_jax.text.embedder import TextEmbedder
  from controlvla_jax.training import checkpoints

  cfg, model, norm_stats, step = checkpoints.load_policy(run_dir)
  run, _ = checkpoints.read_run_config(run_dir)
  embedder = TextEmbedder(run.data.text_encoder, run.data.text_cache_dir)
  policy = ServingPolicy(cfg, model, norm_stats, embedder, crop_scale=run.data.crop_scale,
                         model_name=f"{cfg.name}@{step}", proprio=run.data.proprio,
                         frame_stride=run.data.frame_stride)
  return policy, run.task
