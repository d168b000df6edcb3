"""`controlvla convert-weights`: a CLIP ViT checkpoint -> our .npz, once, so training needs no torch.

  controlvla convert-weights --input ViT-B-16.safetensors --layout auto \
      --out ~/.cache/controlvla_jax/weights/clip_vit_b16

Then point the config's `vision.weights` at the --out folder.
"""

from __future__ import annotations

import argparse
import dataclasses


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from controlvla_jax.weights.clip_vision import LAYOUTS, default_weights_dir

  parser.add_argument(
    "--input",
    required=True,
    help="checkpoint file: .safetensors, .npz, or a PyTorch file where torch is installed",
  )
  parser.add_argument(
    "--layout",
    default="auto",
    choices=("auto",) + LAYOUTS,
    help="key names: OpenAI/open_clip, Hugging Face CLIPVisionModel/CLIPModel, or timm",
  )
  parser.add_argument(
    "--out",
    default=str(default_weights_dir() / "clip_vit_b16"),
    help="folder to write vision.npz into (default: %(default)s)",
  )
  parser.add_argument("--variant", default="paper", help="policy config whose vision tower to fill")
  parser.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="FIELD=VALUE",
    help="override a VisionConfig field, e.g. --set image_size=336 (repeatable)",
  )


def _vision_config(variant: str, overrides: list[str]):
  from controlvla_jax.models import config

  if variant not in config.VARIANTS:
    raise SystemExit(f"unknown variant {variant!r}; known: {sorted(config.VARIANTS)}")
  cfg = config.VARIANTS[variant]().vision
  fields = {f.name: f for f in dataclasses.fields(cfg) if f.name != "weights"}
  changes = {}
  for item in overrides:
    name, _, value = item.partition("=")
    if name not in fields:
      raise SystemExit(
        f"--set {item}: VisionConfig has no field {name!r}; fields: {sorted(fields)}"
      )
    kind = type(getattr(cfg, name))
    changes[name] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
  return dataclasses.replace(cfg, **changes)


def run(args: argparse.Namespace) -> int:
  from controlvla_jax.weights import clip_vision

  cfg = _vision_config(args.variant, args.set)
  out, report = clip_vision.convert_vision_file(args.input, args.out, cfg, args.layout)
  print(f"{args.input}: {report['layout']} layout -> {out}")
  if report["unused"]:
    print(
      f"left unused ({len(report['unused'])}: projection heads, other towers): "
      + ", ".join(report["unused"][:8])
      + (" ..." if len(report["unused"]) > 8 else "")
    )
  return 0
