"""A loaded text encoder: its NNX module, its tokenizer and one jitted apply (used by embedder.py)."""

from __future__ import annotations

import json
import pathlib

import jax
import numpy as np
import tokenizers
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.text import clip_text, minilm

EOT = "<|endoftext|>"  # CLIP's end-of-text token, whose hidden state is the text's embedding


class Tower:
  """`tower(ids [B, T] int32, mask [B, T] bool) -> [B, dim]`, compiled once per (B, T)."""

  def __init__(self, module: nnx.Module, tokenizer: tokenizers.Tokenizer, max_length: int):
    self.module, self.tokenizer, self.max_length = module, tokenizer, max_length
    self._apply = nnx_utils.module_jit(module.__call__)

  def __call__(self, ids: np.ndarray, mask: np.ndarray) -> jax.Array:
    if ids.shape[1] > self.max_length:
      raise ValueError(f"{ids.shape[1]} tokens: this encoder takes at most {self.max_length}")
    return self._apply(ids, mask)


def tokenizer(path: pathlib.Path, max_length: int) -> tokenizers.Tokenizer:
  """The tokenizer.json's pipeline, truncating to `max_length` tokens (special ones included)."""
  tok = tokenizers.Tokenizer.from_file(str(path))
  tok.no_padding()  # the embedder pads to its length buckets itself
  tok.enable_truncation(max_length)
  return tok


def _hf_text_heads(folder: pathlib.Path) -> int | None:
  """The text tower's heads from a Hugging Face config.json beside the weights, if there is one."""
  path = folder / "config.json"
  if not path.is_file():
    return None
  config = json.loads(path.read_text())
  return config.get("text_config", config).get("num_attention_heads")


def load(kind: str, files: dict) -> Tower:
  """`files` as `embedder.locate` returns them."""
  if kind == "minilm":
    max_length = minilm.check_sentence_transformer(files["model_dir"])
    return Tower(
      minilm.load(files["model_dir"]), tokenizer(files["tokenizer"], max_length), max_length
    )
  if kind == "clip":
    probe = tokenizers.Tokenizer.from_file(str(files["tokenizer"]))
    eot = probe.token_to_id(EOT)
    if eot is None:
      raise ValueError(f"{files['tokenizer']} has no {EOT} token: not a CLIP tokenizer")
    module = clip_text.load(
      files["weights"], eot_token_id=eot, num_heads=_hf_text_heads(files["model_dir"])
    )
    n = module.cfg.context_length
    return Tower(module, tokenizer(files["tokenizer"], n), n)
  raise ValueError(f"unknown text encoder {kind!r}")
