"""Training-time real-time chunking (Black et al. 2025, arXiv 2512.05964): the policy learns to
continue a given clean prefix, so a prefix needs no guidance at inference.

Per training example a prefix length d in [0, max_delay] is drawn (`delays`); the chunk's first d
actions are left clean in the noised input (noise level zero: DDPM's x_0, flow matching's t = 0
end) and out of the loss, which is the mean over the remaining non-padded actions. The sampler
conditions the same way (`clean=True` of diffusion.ddim_sample and flow.euler_sample): the prefix
positions of x_t hold the clean prefix before every denoising step, the time token is the
chunk's time as ever. The denoiser has one time token for the whole chunk (models/denoiser.py),
so unlike pi0's per-token time the prefix is told apart by its content, identically at training
and at inference.

The draw uses its own key stream (a fold of the sample's key), so the head's noise, timesteps
and dropout are the draws a policy without a prefix makes; no `PrefixTraining` (max_delay 0)
is that policy bit for bit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Bool, Int

from controlvla_jax import keys

DISTRIBUTIONS = ("uniform", "exponential")
DELAY_STREAM = 0x52544321  # fold_in constant of the delay draw (apart from the head's splits)


@dataclasses.dataclass(frozen=True)
class PrefixTraining:
  """How prefix lengths are drawn: d in [0, max_delay], uniformly, or with "exponential"
  weights exp(-d / scale) (more short prefixes, as the delays a robot mostly sees)."""

  max_delay: int
  distribution: str = "uniform"
  scale: float = 2.0

  def __post_init__(self):
    if self.max_delay < 1 or self.distribution not in DISTRIBUTIONS or not self.scale > 0:
      raise ValueError(
        f"PrefixTraining(max_delay={self.max_delay}, distribution={self.distribution!r}, "
        f"scale={self.scale}): need max_delay >= 1, one of {DISTRIBUTIONS}, scale > 0"
      )

  def probabilities(self) -> np.ndarray:
    """float64 [max_delay + 1]: P(d) for d = 0 .. max_delay."""
    d = np.arange(self.max_delay + 1, dtype=np.float64)
    w = np.ones_like(d) if self.distribution == "uniform" else np.exp(-d / self.scale)
    return w / w.sum()


def delays(spec: PrefixTraining, keys_B: jax.Array) -> Int[jax.Array, " B"]:
  """int32 [B] prefix lengths, entry b from sample b's key [B] (keys.py)."""
  k = keys.fold(keys_B, DELAY_STREAM)
  logits = jnp.asarray(np.log(spec.probabilities()), jnp.float32)
  return jax.vmap(lambda key: jax.random.categorical(key, logits))(k).astype(jnp.int32)


def given(spec: PrefixTraining, keys_B: jax.Array, horizon: int) -> Bool[jax.Array, "B A"]:
  """bool [B, A]: True at the positions each sample gets as a clean prefix (its first d)."""
  return jnp.arange(horizon)[None, :] < delays(spec, keys_B)[:, None]


def loss_positions(
  spec: PrefixTraining | None, keys_B: jax.Array, is_pad_BxA: jax.Array
) -> Bool[jax.Array, "B A"]:
  """bool [B, A]: the actions the loss averages over (not padding, not a given prefix)."""
  valid = ~is_pad_BxA
  if spec is None:
    return valid
  return valid & ~given(spec, keys_B, is_pad_BxA.shape[-1])
