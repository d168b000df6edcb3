"""Writes tests/fixtures/clip_reference.npz: tiny random Hugging Face CLIP towers and their outputs.

The tests load these weights (real Hugging Face names, tiny shapes) through our loaders, also
renamed into the OpenAI and timm layouts, and check our Flax towers reproduce the PyTorch outputs:
that pins the conv / in-projection / head layouts, quick_gelu, the causal mask and EOT pooling.
Run it once in a throwaway venv with the CPU torch (see scripts/make_minilm_reference.py):

  /tmp/refvenv/bin/pip install torch==2.13.0 && /tmp/refvenv/bin/pip install transformers
  /tmp/refvenv/bin/python scripts/make_clip_reference.py
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import torch
import transformers

MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)
VISION = dict(
  hidden_size=16,
  intermediate_size=64,
  num_hidden_layers=2,
  num_attention_heads=2,
  image_size=16,
  patch_size=8,
  hidden_act="quick_gelu",
  projection_dim=8,
)
TEXT = dict(
  vocab_size=64,
  hidden_size=16,
  intermediate_size=64,
  num_hidden_layers=2,
  num_attention_heads=2,
  max_position_embeddings=8,
  hidden_act="quick_gelu",
  projection_dim=8,
  eos_token_id=63,
  bos_token_id=62,
  pad_token_id=0,
)


def _randomize(model: torch.nn.Module) -> None:
  """Random values everywhere (LayerNorms too), so a swapped or transposed tensor shows."""
  with torch.no_grad():
    for p in model.parameters():
      p.copy_(
        torch.randn_like(p) * 0.2 + (1.0 if p.ndim == 1 and "norm" in _name(model, p) else 0.0)
      )


def _name(model, param) -> str:
  return next(n for n, p in model.named_parameters() if p is param).lower()


def _vision(out: dict) -> None:
  model = transformers.CLIPVisionModel(transformers.CLIPVisionConfig(**VISION)).eval()
  _randomize(model)
  images = np.random.default_rng(0).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
  pixels = (torch.tensor(images, dtype=torch.float32) / 255 - torch.tensor(MEAN)) / torch.tensor(
    STD
  )
  with torch.no_grad():
    hidden = model(pixel_values=pixels.permute(0, 3, 1, 2)).last_hidden_state
    tokens = model.post_layernorm(hidden)  # all tokens, as our encoder returns them
  out.update({f"vision/{k}": v.numpy() for k, v in model.state_dict().items()})
  out["vision_images"], out["vision_tokens"] = images, tokens.numpy()


def _text(out: dict) -> None:
  model = transformers.CLIPTextModelWithProjection(transformers.CLIPTextConfig(**TEXT)).eval()
  _randomize(model)
  # Row 0 pads with 0 after EOT (OpenAI's tokenizer), row 1 with EOT itself (Hugging Face's).
  ids = np.array([[62, 5, 17, 33, 63, 0, 0, 0], [62, 40, 2, 9, 11, 21, 63, 63]], np.int64)
  with torch.no_grad():
    embeds = model(input_ids=torch.tensor(ids)).text_embeds
  out.update({f"text/{k}": v.numpy() for k, v in model.state_dict().items()})
  out["text_ids"], out["text_embeds"] = ids.astype(np.int32), embeds.numpy()


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  default = (
    pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "clip_reference.npz"
  )
  parser.add_argument("--out", type=pathlib.Path, default=default)
  args = parser.parse_args()
  torch.manual_seed(0)
  out: dict = {}
  _vision(out)
  _text(out)
  out["versions"] = np.array(f"torch {torch.__version__}, transformers {transformers.__version__}")
  np.savez(args.out, **out)
  print(f"wrote {args.out}: {len(out)} arrays, {args.out.stat().st_size // 1024} KiB")


if __name__ == "__main__":
  main()
