"""Pretrained weights from other code bases' files into this project's NNX states, in one place.

  tensors.py      reading files (.safetensors, .npz, PyTorch), the rule-checked conversion, the
                  check against an abstract state, and our own .npz format
  clip_vision.py  CLIP ViT-B/16 (OpenAI/open_clip, Hugging Face, timm) -> models.vision
  clip_text.py    CLIP's text tower -> text.clip_text
  minilm.py       MiniLM-L6 (Hugging Face BERT) -> text.minilm

It sits above `models` (it builds the abstract VisionEncoder) and below `text` and `training`.
"""
