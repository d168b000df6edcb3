"""An alias of controlvla_jax/keys.py, the random-key helpers, which moved to the package root so
that the data pipeline can use them without importing the model package. It stays only for the
training step (training/step.py), whose import moves with its owner's next change."""

from controlvla_jax.keys import bits, fold, is_per_sample, normal, per_sample, randint, split

__all__ = ["bits", "fold", "is_per_sample", "normal", "per_sample", "randint", "split"]
