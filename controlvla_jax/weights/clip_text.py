"""CLIP's text tower (OpenAI/open_clip or Hugging Face names) onto `text.clip_text.ClipText`.

Its residual blocks are the ViT's (`clip_vision.block_rules`); around them the token and position
embeddings, ln_final and the projection to the joint space. The config is read for its sizes only
(`vocab_size`, `width`, `context_length`, `embed_dim`, `depth`, `num_heads`: a
`text.clip_text.ClipTextConfig`), so this package does not import the text towers.
"""

from __future__ import annotations

from controlvla_jax.weights.clip_vision import block_rules
from controlvla_jax.weights.tensors import Rule


def text_rules(layout: str, cfg):
  """-> (rules, in_scope, ignored) for the text tower of an "openai" or "hf" file."""
  w, v, c, e = cfg.width, cfg.vocab_size, cfg.context_length, cfg.embed_dim
  if layout == "openai":
    names = (
      "token_embedding.weight",
      "positional_embedding",
      "transformer.resblocks.{}.",
      "ln_final.",
    )
    projection = Rule("text_projection", (w, e), ("projection",))  # used as x @ P
    in_scope = lambda k: not k.startswith("visual.")
    ignored = {"logit_scale", "input_resolution", "context_length", "vocab_size"}  # JIT-file extras
  elif layout == "hf":
    names = (
      "text_model.embeddings.token_embedding.weight",
      "text_model.embeddings.position_embedding.weight",
      "text_model.encoder.layers.{}.",
      "text_model.final_layer_norm.",
    )
    projection = Rule(
      "text_projection.weight", (e, w), ("projection",), lambda a: (a.T,)
    )  # a Linear
    in_scope = lambda k: k.startswith(("text_model.", "text_projection."))
    ignored = {"text_model.embeddings.position_ids"}
  else:
    raise ValueError(f"unknown text layout {layout!r}: expected 'openai' or 'hf'")
  rules = [
    Rule(names[0], (v, w), ("token_embedding/embedding",)),
    Rule(names[1], (c, w), ("pos_embedding",)),
    projection,
    Rule(names[3] + "weight", (w,), ("ln_final/scale",)),
    Rule(names[3] + "bias", (w,), ("ln_final/bias",)),
  ]
  for i in range(cfg.depth):
    rules += block_rules(layout, names[2].format(i), f"blocks/{i}/", w, cfg.num_heads, 4 * w)
  return rules, in_scope, ignored.__contains__
