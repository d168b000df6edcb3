"""Random keys of a training step: one key per sample, so a step's draws do not depend on how its
batch is split. A leaf below data/ and models/: both draw with these.

A training loss gets a key array `keys_B` [B] (`per_sample(rng, B)`: key b is fold_in(rng, b)),
and every draw for sample b comes from key b: its noise, its timestep, its dropout masks. A batch
of 64 and four micro-batches of 16 given the matching slices of the same keys therefore draw the
same numbers (gradient accumulation, training/step.py), as do 1 and 8 devices. A scalar key is
still accepted where a module is called outside training (it is one key for the whole call).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def per_sample(rng: jax.Array, batch: int, offset: int | jax.Array = 0) -> jax.Array:
  """[batch] keys: fold_in(rng, offset + b)."""
  return jax.vmap(lambda i: jax.random.fold_in(rng, i))(jnp.arange(batch) + offset)


def is_per_sample(rng: jax.Array) -> bool:
  return rng.ndim == 1


def fold(rng: jax.Array | None, i: int) -> jax.Array | None:
  """fold_in(rng, i) of a key or of each key of a [B] array; None stays None."""
  if rng is None:
    return None
  if is_per_sample(rng):
    return jax.vmap(lambda k: jax.random.fold_in(k, i))(rng)
  return jax.random.fold_in(rng, i)


def split(rng: jax.Array, n: int) -> tuple[jax.Array, ...]:
  """n independent keys (each [B] for per-sample keys)."""
  if is_per_sample(rng):
    return tuple(jax.vmap(lambda k: jax.random.split(k, n))(rng).T)
  return tuple(jax.random.split(rng, n))


def normal(rng: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
  """Standard normal of `shape`; with per-sample keys, row b of shape[0] from key b."""
  if is_per_sample(rng):
    _check(rng, shape)
    return jax.vmap(lambda k: jax.random.normal(k, shape[1:], dtype))(rng)
  return jax.random.normal(rng, shape, dtype)


def randint(rng: jax.Array, batch: int, low: int, high: int) -> jax.Array:
  """[batch] integers in [low, high); with per-sample keys, entry b from key b."""
  if is_per_sample(rng):
    _check(rng, (batch,))
    return jax.vmap(lambda k: jax.random.randint(k, (), low, high))(rng)
  return jax.random.randint(rng, (batch,), low, high)


def bits(rng: jax.Array, n: int) -> jax.Array:
  """n uint32 words: [n], or [B, n] with per-sample keys."""
  if is_per_sample(rng):
    return jax.vmap(lambda k: jax.random.bits(k, (n,), jnp.uint32))(rng)
  return jax.random.bits(rng, (n,), jnp.uint32)


def _check(rng: jax.Array, shape: tuple[int, ...]) -> None:
  if not shape or shape[0] != rng.shape[0]:
    raise ValueError(f"{rng.shape[0]} per-sample keys for an array of shape {shape}")
