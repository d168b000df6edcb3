"""CLIP's text tower: Hugging Face and OpenAI names against PyTorch, and through the embedder."""

import pathlib

import numpy as np
import pytest
import tokenizers
from safetensors import numpy as st
from tokenizers import models, pre_tokenizers, processors

from controlvla_jax.text import clip_text
from controlvla_jax.text.embedder import TextEmbedder
from controlvla_jax.weights.tensors import WeightsMismatchError

FIXTURE = np.load(pathlib.Path(__file__).parent.parent / "fixtures" / "clip_reference.npz")
CFG = clip_text.ClipTextConfig(
  vocab_size=64, width=16, depth=2, num_heads=2, context_length=8, embed_dim=8, eot_token_id=63
)


def save_file(tensors: dict, path: str) -> None:
  # safetensors writes a non-contiguous array's buffer as it lies in memory: give it C order.
  st.save_file({k: np.ascontiguousarray(a) for k, a in tensors.items()}, path)


def hf_tensors() -> dict:
  return {k[len("text/") :]: FIXTURE[k] for k in FIXTURE.files if k.startswith("text/")}


def openai_tensors() -> dict:
  hf = hf_tensors()
  out = {
    "token_embedding.weight": hf["text_model.embeddings.token_embedding.weight"],
    "positional_embedding": hf["text_model.embeddings.position_embedding.weight"],
    "text_projection": hf["text_projection.weight"].T,
    "logit_scale": np.ones((), np.float32),
    "ln_final.weight": hf["text_model.final_layer_norm.weight"],
    "ln_final.bias": hf["text_model.final_layer_norm.bias"],
    "visual.class_embedding": np.ones(16, np.float32),
  }  # the image tower is not the text tower's
  for i in range(2):
    src, dst = f"text_model.encoder.layers.{i}.", f"transformer.resblocks.{i}."
    for ours, theirs in (
      ("ln_1", "layer_norm1"),
      ("ln_2", "layer_norm2"),
      ("attn.out_proj", "self_attn.out_proj"),
      ("mlp.c_fc", "mlp.fc1"),
      ("mlp.c_proj", "mlp.fc2"),
    ):
      for p in ("weight", "bias"):
        out[f"{dst}{ours}.{p}"] = hf[f"{src}{theirs}.{p}"]
    for p in ("weight", "bias"):
      out[f"{dst}attn.in_proj_{p}"] = np.concatenate(
        [hf[f"{src}self_attn.{n}_proj.{p}"] for n in "qkv"]
      )
  return out


@pytest.mark.parametrize("make", [hf_tensors, openai_tensors], ids=["hf", "openai"])
def test_text_tower_matches_pytorch(tmp_path, make):
  save_file(make(), str(tmp_path / "clip.safetensors"))
  tower = clip_text.load(tmp_path / "clip.safetensors", CFG)
  got = np.asarray(tower(FIXTURE["text_ids"]))
  np.testing.assert_allclose(got, FIXTURE["text_embeds"], atol=2e-5)


def test_config_is_inferred_from_either_layout():
  for make, layout in ((hf_tensors, "hf"), (openai_tensors, "openai")):
    got_layout, cfg = clip_text.infer_config(make(), eot_token_id=63)
    assert got_layout == layout
    assert (cfg.vocab_size, cfg.width, cfg.depth, cfg.context_length, cfg.embed_dim) == (
      64,
      16,
      2,
      8,
      8,
    )


def test_missing_and_misshaped_text_tensors_are_named(tmp_path):
  tensors = openai_tensors()
  del tensors["ln_final.bias"]
  tensors["text_projection"] = tensors["text_projection"].T
  save_file(tensors, str(tmp_path / "clip.safetensors"))
  with pytest.raises(WeightsMismatchError, match="1 missing, 0 extra, 1 mis-shaped") as err:
    clip_text.load(tmp_path / "clip.safetensors", CFG)
  assert err.value.missing == ["ln_final.bias"] and err.value.misshaped[0][0] == "text_projection"


def _clip_like_tokenizer() -> tokenizers.Tokenizer:
  """Word-level stand-in for CLIP's BPE: w0..w61, <|startoftext|> = 62, <|endoftext|> = 63."""
  vocab = {f"w{i}": i for i in range(62)} | {"<|startoftext|>": 62, "<|endoftext|>": 63}
  tok = tokenizers.Tokenizer(models.WordLevel(vocab, unk_token="w0"))
  tok.pre_tokenizer = pre_tokenizers.Whitespace()
  tok.post_processor = processors.TemplateProcessing(
    single="<|startoftext|> $A <|endoftext|>",
    special_tokens=[("<|startoftext|>", 62), ("<|endoftext|>", 63)],
  )
  return tok


def test_embedder_runs_the_clip_tower_from_a_folder(tmp_path):
  folder = tmp_path / "clip_text"
  folder.mkdir()
  save_file(openai_tensors(), str(folder / "ViT-tiny.safetensors"))
  _clip_like_tokenizer().save(str(folder / "tokenizer.json"))
  (folder / "config.json").write_text(
    '{"text_config": {"num_attention_heads": 2}}'
  )  # as HF's CLIPModel
  embedder = TextEmbedder("clip", cache_dir=tmp_path / "cache", weights=folder)
  # Fixture row 0 is [SOT, 5, 17, 33, EOT, 0, 0, 0]; a long text is truncated to 8 tokens, EOT kept.
  got = embedder(["w5 w17 w33", " ".join(f"w{i}" for i in range(20))])
  assert embedder.dim == 8 and got.shape == (2, 8)
  np.testing.assert_allclose(got[0], FIXTURE["text_embeds"][0], atol=2e-5)
  ids = [62] + list(range(6)) + [63]
  np.testing.assert_allclose(
    got[1], np.asarray(embedder._load().module(np.array([ids]))[0]), atol=1e-6
  )
