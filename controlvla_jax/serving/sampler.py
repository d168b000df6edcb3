"""The jitted sampler of the serving policy, over padded batches of a few fixed sizes.

Each request has its own seed: row b's noise is normal(key(seed_b), [T_a, D_a]), which is the
same draw a batch of one makes with that seed, so a request gets the same noise alone or batched.
A group of n requests runs at the smallest compiled batch size >= n (more than the largest runs
in several calls); the padding rows repeat the first request and are dropped. Prefix modes are
static: a call serves requests of one mode (None, "hard", "soft" or "clean": a prefix kept clean
at every step, for a policy trained with training-time real-time chunking), each a compiled
function.

Batched and single calls agree to float rounding (about 1e-6 in normalized units on CPU), not
bit for bit: XLA's matmul kernels block differently per batch size.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils, types
from controlvla_jax.models import diffusion, policy as policy_lib
from controlvla_jax.serving.request import ModelInput

MODES = (None, "hard", "soft", "clean")


def _sample(
  model: policy_lib.ControlVLAPolicy,
  obs: types.Observation,
  seeds_B: jax.Array,
  prefix: diffusion.Prefix | None,
  *,
  mode: str | None,
) -> jax.Array:
  memory, control = model.encode_observation(obs)
  shape = (model.cfg.action_horizon, model.cfg.action_dim)
  noise = jax.vmap(lambda s: jax.random.normal(jax.random.key(s), shape, jnp.float32))(seeds_B)
  hard, clean = mode == "hard", mode == "clean"
  return policy_lib.sample_chunk(model.denoiser, memory, control, noise, prefix, hard, clean)


class BatchSampler:
  """Normalized action chunks for ModelInputs, one jitted call per compiled batch size.

  Args:
    model: the `ControlVLAPolicy`; its state is split off once and jitted over.
    batch_sizes: the compiled batch sizes (1 is always among them).
  """

  def __init__(self, model: nnx.Module, batch_sizes: Sequence[int] = (1,)):
    if any(int(b) < 1 for b in batch_sizes):
      raise ValueError(f"batch sizes must be >= 1, got {list(batch_sizes)}")
    self.batch_sizes = tuple(sorted({1, *map(int, batch_sizes)}))
    # nnx_utils.pure, not module_jit: `_sample` is no method of the policy, and the state stays
    # an argument of each call, the one the server's policy reports as its parameters.
    graphdef, self.state = nnx.split(model)
    self._jit = jax.jit(nnx_utils.pure(graphdef, _sample), static_argnames="mode")

  def bucket(self, n: int) -> int:
    """The compiled batch size a group of n (<= the largest) runs at."""
    return next(b for b in self.batch_sizes if b >= n)

  def __call__(
    self, inputs: Sequence[ModelInput], text_NxD: np.ndarray, seeds: Sequence[int], mode: str | None
  ) -> tuple[np.ndarray, float]:
    """Samples one chunk per request.

    Args:
      inputs: the requests' ModelInputs (serving/request.py), all of prefix mode `mode`; at most
        the largest batch size.
      text_NxD: float32 [len(inputs), D_t], each instruction's embedding.
      seeds: one int in [0, 2**32) per request.
      mode: one of MODES.

    Returns:
      normalized actions float32 [len(inputs), T_a, D_a], and the jitted call's wall time in ms.
    """
    n = len(inputs)
    if not 0 < n <= self.batch_sizes[-1] or len(seeds) != n or mode not in MODES:
      raise ValueError(f"{n} requests, {len(seeds)} seeds, mode {mode!r}")
    if any(x.prefix_mode != mode for x in inputs) or len(text_NxD) != n:
      raise ValueError(f"requests of several prefix modes, or {len(text_NxD)} embeddings for {n}")
    order = list(range(n)) + [0] * (self.bucket(n) - n)  # pad with the first request
    obs, prefix = batch([inputs[i] for i in order], np.asarray(text_NxD)[order], mode)
    seeds_B = np.asarray([seeds[i] for i in order], np.uint32)
    start = time.perf_counter()
    actions = np.asarray(self._jit(self.state, obs, seeds_B, prefix, mode=mode))
    return actions[:n], (time.perf_counter() - start) * 1e3


def batch(
  inputs: Sequence[ModelInput], text_BxD: np.ndarray, mode: str | None
) -> tuple[types.Observation, diffusion.Prefix | None]:
  """B requests stacked into the model's Observation [B, ...] and, with a mode, their Prefix."""
  stack = lambda field: np.stack([getattr(x, field) for x in inputs])
  obs = types.Observation(
    image=stack("image"),
    proprio=stack("proprio"),
    text_embedding=text_BxD,
    object_masks=None if inputs[0].object_masks is None else stack("object_masks"),
  )
  if mode is None:
    return obs, None
  return obs, diffusion.Prefix(
    np.stack([x.prefix.actions for x in inputs]), np.stack([x.prefix.weights for x in inputs])
  )
