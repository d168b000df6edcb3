"""Frozen text encoders (MiniLM-L6 offline by default, CLIP's text tower where its weights are).

Import `controlvla_jax.text.embedder.TextEmbedder`; this package itself imports nothing heavy.
The towers' weight conversion is in `controlvla_jax.weights`.
"""
