"""The ControlVLA policy: encoders -> memory -> denoiser with its action head (DDPM/DDIM or flow
matching, `cfg.head`), with an optional object branch.

Memory tokens, in order: T_o x (vision tokens of the frame), the proprio tokens (one per frame,
or with `proprio_keys` one per key and frame, key-major, as released), the text token,
then the time token (added per denoising step by the denoiser). Control memory: N x (position,
shape) object tokens of the current frame only, then the time token: the released code's control
observation horizon is 1. An Observation still carries T_o frames of masks (the pipeline and the
wire format keep their shape; one frame, [B, 1, N, H, W], is accepted too); only the last is read.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Float, Float32, Key

from controlvla_jax import nnx_utils, types
from controlvla_jax.models import (
  attention,
  denoiser,
  diffusion,
  object_encoder,
  prefix_training,
  remat,
  vision,
)
from controlvla_jax.models.config import PolicyConfig

init = attention.default_init

# Parameters that exist only with the object branch: taken from init when a pre-trained
# checkpoint (which has none of them) is loaded, and trained by every fine-tuning mode.
OBJECT_BRANCH_PATTERN = re.compile(
  r"^object_encoder/|/cross_attn/(key_z|value_z)/|^denoiser/control_pos$"
)


class ControlVLAPolicy(nnx.Module):
  def __init__(self, cfg: PolicyConfig, rng: jax.Array):
    rngs = nnx_utils.InitRngs(rng)  # nnx.Rngs' keys, without its quadratic tracing
    d, dt = cfg.denoiser.width, cfg.compute.jnp_dtype
    self.cfg = cfg
    self.vision = vision.build(cfg.vision, rngs=rngs, compute=cfg.compute, remat_policy=cfg.remat)
    linear = lambda n_in, n_out: nnx.Linear(n_in, n_out, kernel_init=init, dtype=dt, rngs=rngs)
    if cfg.vision_proj == "linear":
      self.vision_proj = linear(cfg.vision.width, d)
    if cfg.proprio_keys:
      self.proprio_keys = nnx.List([linear(n, d) for n in cfg.proprio_keys])
    else:
      self.proprio_in = linear(cfg.proprio_dim, d)
      self.proprio_out = linear(d, d)
    self.text_proj = linear(cfg.text_dim, d)
    self.denoiser = denoiser.Denoiser(cfg, rngs=rngs)
    if cfg.object_branch:  # created last, so the pre-trained parameters keep their init keys
      self.object_encoder = object_encoder.ObjectEncoder(cfg.objects, d, rngs=rngs)

  def encode_observation(
    self, obs: types.Observation
  ) -> tuple[Float[jax.Array, "B M D"], Float[jax.Array, "B C D"] | None]:
    """-> memory [B, M, D] without the time token, control [B, C, D] (or None)."""
    b, t = obs.image.shape[:2]
    tokens = self.vision(obs.image)  # [B, T_o, V, D_v]
    if self.cfg.vision_proj == "linear":
      tokens = self.vision_proj(tokens)  # [B, T_o, V, D]
    tokens = tokens.reshape(b, -1, tokens.shape[-1])
    proprio = self.encode_proprio(obs.proprio)
    text = self.text_proj(obs.text_embedding)[:, None, :]
    memory = jnp.concatenate([tokens, proprio, text], axis=1)
    control = None
    if self.cfg.object_branch:
      if obs.object_masks is None:
        raise ValueError("this policy has an object branch: the observation needs object_masks")
      control = self.object_encoder(obs.object_masks[:, -1])  # the current frame
    return memory, control

  def encode_proprio(self, proprio_BxTxP: jax.Array) -> jax.Array:
    """-> [B, T_o, D] (one MLP token per frame), or with proprio_keys [B, K * T_o, D]: a linear
    token per key and frame, key-major, in the released encoder's order."""
    if not self.cfg.proprio_keys:
      return self.proprio_out(jax.nn.gelu(self.proprio_in(proprio_BxTxP)))
    bounds = np.cumsum((0,) + self.cfg.proprio_keys)
    return jnp.concatenate(
      [
        proj(proprio_BxTxP[..., lo:hi])
        for proj, lo, hi in zip(self.proprio_keys, bounds[:-1], bounds[1:], strict=True)
      ],
      axis=1,
    )

  def compute_loss(
    self,
    batch: types.Batch,
    rng: Key[jax.Array, ""] | Key[jax.Array, " B"],
    prefix: prefix_training.PrefixTraining | None = None,
  ) -> Float32[jax.Array, ""]:
    """The head's loss (DDPM epsilon or flow velocity), averaged over non-padded actions (and,
    with `prefix`, over the actions after each sample's clean prefix). -> scalar."""
    memory, control = self.encode_observation(batch.observation)
    return self.denoiser.loss(batch.actions, batch.action_is_pad, memory, control, rng, prefix)

  def sample_actions(
    self,
    obs: types.Observation,
    rng: Key[jax.Array, ""],
    prefix: diffusion.Prefix | None = None,
    hard: bool = False,
    clean: bool = False,
  ) -> Float32[jax.Array, "B T_a D_a"]:
    """One action chunk by the head's sampler (DDIM or Euler): -> normalized actions [B, T_a, D_a].

    `prefix` (normalized) conditions the chunk on the actions it must continue, kept exactly
    with `hard`, kept clean at every step with `clean` (a policy trained with
    train.rtc_max_delay > 0), else by real-time chunking's guidance (diffusion.ddim_sample,
    flow.euler_sample)."""
    memory, control = self.encode_observation(obs)
    b = obs.image.shape[0]
    noise = jax.random.normal(rng, (b, self.cfg.action_horizon, self.cfg.action_dim), jnp.float32)
    return sample_chunk(self.denoiser, memory, control, noise, prefix, hard, clean)


def create(cfg: PolicyConfig, rng: jax.Array) -> ControlVLAPolicy:
  """The policy of `cfg` with freshly initialized parameters (`rng`), once the config is checked.

  The policy's own factory, so the config module need not import this one.
  """
  if cfg.proprio_keys and sum(cfg.proprio_keys) != cfg.proprio_dim:
    raise ValueError(
      f"proprio_keys {cfg.proprio_keys} do not add up to proprio_dim {cfg.proprio_dim}"
    )
  _ = cfg.compute  # validates compute_dtype and attention
  remat.check(cfg.remat)
  if cfg.object_branch and cfg.objects.num_objects < 1:
    raise ValueError(
      "the object branch needs objects.num_objects >= 1: name the task's objects "
      "(object_names) and set model.objects.num_objects to their count"
    )
  return ControlVLAPolicy(cfg, rng)


def factory(cfg: PolicyConfig) -> Callable[[jax.Array], ControlVLAPolicy]:
  """`rng -> create(cfg, rng)`: what `nnx_utils.abstract` and the train state's `create` take."""
  return functools.partial(create, cfg)


def sample_chunk(
  denoiser_: denoiser.Denoiser,
  memory_BxMxD: Float[jax.Array, "B M D"],
  control_BxCxD: Float[jax.Array, "B C D"] | None,
  noise_BxAxE: Float[jax.Array, "B A E"],
  prefix: diffusion.Prefix | None = None,
  hard: bool = False,
  clean: bool = False,
) -> Float32[jax.Array, "B A E"]:
  """The head's sampler (DDIM or Euler) from `noise` given the memory tokens: their
  keys/values, and the time token's for every step, are computed once for the chunk.
  -> x_0 [B, A, E]."""
  head = denoiser.action_head(denoiser_.cfg)
  b = noise_BxAxE.shape[0]
  cache = denoiser_.encode_memory(memory_BxMxD, control_BxCxD)
  time_kv = denoiser_.time_kv(jnp.asarray(head.step_times))  # leaves [S, 1, H, K]

  def predict(x, t, i):
    this_step = jax.tree.map(lambda kv: kv[i][None], time_kv)  # step i's: [1, 1, H, K]
    return denoiser_(x, jnp.full((b,), t), cache, time_kv=this_step)

  return head.sample(predict, noise_BxAxE, prefix=prefix, hard=hard, clean=clean)


def param_paths(state: nnx.State) -> list[str]:
  """'a/b/c' path of every array leaf of an nnx.State, in tree order."""
  return list(nnx_utils.flat_state(state))


def with_compute_dtype(model: ControlVLAPolicy, compute_dtype: str) -> ControlVLAPolicy:
  """The same parameters in a policy that computes in `compute_dtype` (serving may pick another
  dtype than training: only the static graph changes, not a parameter)."""
  cfg = model.cfg.replace(compute_dtype=compute_dtype)
  graphdef = nnx.graphdef(nnx_utils.abstract(factory(cfg)))
  return nnx.merge(graphdef, nnx.state(model))
