"""Instructions: which of an episode's three each window gets, and their embeddings.

DROID gives up to three phrasings per episode (`language_instruction`, `_2`, `_3`; the first may
be empty): in training every window draws one of the non-empty ones, so an episode teaches all
its phrasings; evaluation takes the first non-empty one.

The text encoder is frozen, so an instruction's embedding never changes: each batch embeds only
the strings it has not seen before (in one call), and DROID's tens of thousands of windows per
instruction cost one encoder call each.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import numpy as np


def pick_instructions(instructions, count: int, rng: np.random.Generator | None) -> np.ndarray:
  """object [count] of str: per window a random non-empty instruction (`rng`), else the first;
  "" where an episode has none."""
  texts = [t.decode() if isinstance(t, bytes) else str(t) for t in instructions]
  texts = [t for t in texts if t.strip()] or [""]
  choice = rng.integers(len(texts), size=count) if rng is not None else np.zeros(count, int)
  return np.asarray(texts, object)[choice] if count else np.zeros(0, object)


class TextEmbeddings:
  """A string -> float32 [D_t] cache in front of `embed_fn(list[str]) -> float32 [N, D_t]`."""

  def __init__(self, embed_fn: Callable[[Sequence[str]], np.ndarray], text_dim: int):
    self._embed_fn, self._dim = embed_fn, text_dim
    self._cache: dict[str, np.ndarray] = {}
    self._lock = threading.Lock()

  def __len__(self) -> int:
    return len(self._cache)

  def __call__(self, texts: Sequence[str]) -> np.ndarray:
    """float32 [len(texts), D_t]."""
    with self._lock:
      missing = sorted({t for t in texts if t not in self._cache})
      if missing:
        vectors = np.asarray(self._embed_fn(missing), np.float32)
        if vectors.shape != (len(missing), self._dim):
          raise ValueError(
            f"embed_fn returned shape {vectors.shape} for {len(missing)} strings; "
            f"expected ({len(missing)}, {self._dim}) (model.text_dim)"
          )
        self._cache.update(zip(missing, vectors, strict=True))
      if not texts:
        return np.zeros((0, self._dim), np.float32)
      return np.stack([self._cache[t] for t in texts])
