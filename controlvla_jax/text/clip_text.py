"""CLIP's text tower in Flax NNX, loaded from OpenAI/open_clip or Hugging Face files.

The file's names map onto ours by `weights.clip_text.text_rules`.

Token + positional embeddings, pre-LN residual blocks (the ViT's, with a causal mask), ln_final,
the hidden state at the end-of-text token, then the projection to the joint space (512-d for
ViT-B/16): what CLIP's `encode_text` returns (not normalized). The causal mask makes the result
independent of what follows the end-of-text token, so any padding and length bucket give the same.

Names: B texts, T tokens, W width, E embedding size.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.models.vision import LN_EPS, ResidualBlock, normal
from controlvla_jax.weights.clip_text import text_rules
from controlvla_jax.weights.tensors import assemble, convert, read_tensors


@dataclasses.dataclass(frozen=True)
class ClipTextConfig:
  vocab_size: int = 49408
  width: int = 512
  depth: int = 12
  num_heads: int = 8
  context_length: int = 77  # positions; longer texts are truncated by the tokenizer
  embed_dim: int = 512
  eot_token_id: int = 49407  # "<|endoftext|>"; pooling takes its first occurrence


class ClipText(nnx.Module):
  """Token ids [B, T] (T <= context_length) -> embeddings [B, E]."""

  def __init__(self, cfg: ClipTextConfig, *, rngs: nnx.Rngs):
    w = cfg.width
    self.cfg = cfg
    self.token_embedding = nnx.Embed(cfg.vocab_size, w, embedding_init=normal, rngs=rngs)
    self.pos_embedding = nnx.Param(normal(rngs.params(), (cfg.context_length, w), jnp.float32))
    self.blocks = nnx.List(
      [ResidualBlock(w, cfg.num_heads, 4 * w, True, rngs=rngs) for _ in range(cfg.depth)]
    )
    self.ln_final = nnx.LayerNorm(w, epsilon=LN_EPS, rngs=rngs)
    self.projection = nnx.Param(normal(rngs.params(), (w, cfg.embed_dim), jnp.float32))

  def __call__(self, ids_BxT: jax.Array, mask_BxT: jax.Array | None = None) -> jax.Array:
    """`mask_BxT` is accepted for a common interface; the causal mask already ignores padding."""
    t = ids_BxT.shape[1]
    x = self.token_embedding(ids_BxT) + self.pos_embedding[...][None, :t]
    causal_TxT = jnp.tril(jnp.ones((t, t), bool))
    for block in self.blocks:
      x = block(x, causal_TxT)
    x = self.ln_final(x)
    eot_B = jnp.argmax(ids_BxT == self.cfg.eot_token_id, axis=-1)
    pooled_BxW = jnp.take_along_axis(x, eot_B[:, None, None], axis=1)[:, 0]
    return pooled_BxW @ self.projection[...]


def infer_config(
  tensors: dict[str, np.ndarray], eot_token_id: int = 49407
) -> tuple[str, ClipTextConfig]:
  """(layout, config) from a file's tensors; heads = width // 64, as in every CLIP text tower."""
  if "token_embedding.weight" in tensors:
    layout, tok, pos = "openai", "token_embedding.weight", "positional_embedding"
    proj = tensors["text_projection"].T
    depth = len({k.split(".")[2] for k in tensors if k.startswith("transformer.resblocks.")})
  elif "text_model.embeddings.token_embedding.weight" in tensors:
    layout, emb = "hf", "text_model.embeddings."
    tok, pos = emb + "token_embedding.weight", emb + "position_embedding.weight"
    proj = tensors["text_projection.weight"]
    depth = len({k.split(".")[3] for k in tensors if k.startswith("text_model.encoder.layers.")})
  else:
    raise ValueError(f"no CLIP text tower in these tensors (first names: {sorted(tensors)[:5]})")
  (v, w), c = tensors[tok].shape, tensors[pos].shape[0]
  return layout, ClipTextConfig(v, w, depth, max(w // 64, 1), c, proj.shape[0], eot_token_id)


def load(
  path, cfg: ClipTextConfig | None = None, eot_token_id: int = 49407, num_heads: int | None = None
) -> ClipText:
  """The text tower of a CLIP checkpoint (either layout), built straight from its weights.

  Without `cfg` the shapes come from the file and the heads from `num_heads` (width // 64 if None).
  """
  tensors = read_tensors(path)
  layout, inferred = infer_config(tensors, eot_token_id)
  cfg = cfg or (dataclasses.replace(inferred, num_heads=num_heads) if num_heads else inferred)
  rules, in_scope, ignored = text_rules(layout, cfg)
  flat = convert(tensors, rules, f"{path} ({layout} layout)", in_scope, ignored)
  graphdef, abstract = nnx.split(nnx_utils.abstract(lambda key: ClipText(cfg, rngs=nnx.Rngs(key))))
  return nnx.merge(graphdef, assemble(abstract, flat, str(path)))
