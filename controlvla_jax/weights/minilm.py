"""Hugging Face BertModel tensors (sentence-transformers' MiniLM-L6) onto `text.minilm.MiniLM`.

The config is read for its sizes only (`vocab_size`, `max_positions`, `type_vocab_size`, `width`,
`num_heads`, `mlp_width`, `depth`: a `text.minilm.BertConfig`), so this package does not import
the text towers.
"""

from __future__ import annotations

from controlvla_jax.weights.tensors import Rule


def bert_rules(cfg) -> list[Rule]:
  """Hugging Face BertModel names -> MiniLM paths (Linear weights [out, in] are transposed)."""
  d, h = cfg.width, cfg.num_heads
  rules = [
    Rule(f"embeddings.{n}_embeddings.weight", (rows, d), (f"{n}_embeddings/embedding",))
    for n, rows in (
      ("word", cfg.vocab_size),
      ("position", cfg.max_positions),
      ("token_type", cfg.type_vocab_size),
    )
  ]
  ln = lambda src, dst: [
    Rule(src + ".weight", (d,), (dst + "/scale",)),
    Rule(src + ".bias", (d,), (dst + "/bias",)),
  ]
  lin = lambda src, dst, i, o: [
    Rule(src + ".weight", (o, i), (dst + "/kernel",), lambda w: (w.T,)),
    Rule(src + ".bias", (o,), (dst + "/bias",)),
  ]
  rules += ln("embeddings.LayerNorm", "embed_ln")
  for i in range(cfg.depth):
    src, dst = f"encoder.layer.{i}.", f"layers/{i}/"
    for name, ours in (("query", "query"), ("key", "key"), ("value", "value")):
      rules.append(
        Rule(
          f"{src}attention.self.{name}.weight",
          (d, d),
          (f"{dst}attn/{ours}/kernel",),
          lambda w: (w.T.reshape(d, h, d // h),),
        )
      )
      rules.append(
        Rule(
          f"{src}attention.self.{name}.bias",
          (d,),
          (f"{dst}attn/{ours}/bias",),
          lambda b: (b.reshape(h, d // h),),
        )
      )
    rules.append(
      Rule(
        f"{src}attention.output.dense.weight",
        (d, d),
        (f"{dst}attn/out/kernel",),
        lambda w: (w.T.reshape(h, d // h, d),),
      )
    )
    rules.append(Rule(f"{src}attention.output.dense.bias", (d,), (f"{dst}attn/out/bias",)))
    rules += ln(f"{src}attention.output.LayerNorm", dst + "attn_ln")
    rules += lin(f"{src}intermediate.dense", dst + "ffn_in", d, cfg.mlp_width)
    rules += lin(f"{src}output.dense", dst + "ffn_out", cfg.mlp_width, d)
    rules += ln(f"{src}output.LayerNorm", dst + "ffn_ln")
  return rules
