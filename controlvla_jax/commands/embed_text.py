"""`controlvla embed-text "pick up the green toy"`: the instruction's embedding size and norm, offline."""

from __future__ import annotations

import argparse

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("texts", nargs="+", help="instructions to embed")
  parser.add_argument("--kind", default="minilm", choices=("minilm", "clip"), help="text encoder")
  parser.add_argument(
    "--weights",
    default=None,
    help="encoder files (default: the MiniLM package; <cache>/weights/clip_text for clip)",
  )
  parser.add_argument("--cache-dir", default=None, help="embedding cache (default: <cache>/text)")


def run(args: argparse.Namespace) -> int:
  from controlvla_jax.text.embedder import TextEmbedder

  embedder = TextEmbedder(args.kind, args.cache_dir, weights=args.weights)
  embeddings = embedder(args.texts)
  for text, row in zip(args.texts, embeddings, strict=True):
    head = " ".join(f"{x:+.4f}" for x in row[:4])
    print(
      f"{text!r}: {args.kind}, size {row.shape[0]}, norm {np.linalg.norm(row):.4f}, [{head} ...]"
    )
  print(
    f"(computed {embedder.num_computed}, cached {len(set(args.texts)) - embedder.num_computed}; "
    f"cache {embedder.cache_dir})"
  )
  return 0
