"""The CLIP ViT loader: three key layouts against PyTorch outputs, and its all-or-nothing checks.

The fixture holds a tiny random Hugging Face CLIPVisionModel (real key names, tiny shapes) and its
outputs (scripts/make_clip_reference.py); the OpenAI and timm files are made from it here by
renaming, as open_clip's and timm's own converters do (q, k, v stacked into one in-projection).
"""

import dataclasses
import pathlib

import jax
import numpy as np
import pytest
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from safetensors.numpy import save_file

from controlvla_jax import cli
from controlvla_jax.models.config import VisionConfig
from controlvla_jax.models.vision import VisionEncoder
from controlvla_jax.weights import clip_vision
from controlvla_jax.weights.tensors import META_KEY, WeightsMismatchError, read_tensors

FIXTURE = np.load(pathlib.Path(__file__).parent.parent / "fixtures" / "clip_reference.npz")
CFG = VisionConfig(
  image_size=16, patch_size=8, width=16, depth=2, num_heads=2, pixel_norm="clip"
)  # the reference is CLIP's own preprocessing
GRAPHDEF = nnx.graphdef(nnx.eval_shape(lambda: VisionEncoder(CFG, rngs=nnx.Rngs(0))))
encode = jax.jit(lambda state, images: nnx.merge(GRAPHDEF, state)(images))


def hf_tensors(prefix: str = "") -> dict:
  return {
    prefix + k[len("vision/") :]: FIXTURE[k] for k in FIXTURE.files if k.startswith("vision/")
  }


def openai_tensors() -> dict:
  hf, v = hf_tensors(), "visual."
  out = {
    v + "conv1.weight": hf["embeddings.patch_embedding.weight"],
    v + "class_embedding": hf["embeddings.class_embedding"],
    v + "positional_embedding": hf["embeddings.position_embedding.weight"],
    v + "proj": np.ones((16, 8), np.float32),
    "logit_scale": np.ones((), np.float32),
    "token_embedding.weight": np.ones((64, 16), np.float32),
  }  # the text tower is not ours
  for ours, theirs in (("ln_pre", "pre_layrnorm"), ("ln_post", "post_layernorm")):
    for p in ("weight", "bias"):
      out[f"{v}{ours}.{p}"] = hf[f"{theirs}.{p}"]
  for i in range(2):
    src, dst = f"encoder.layers.{i}.", f"{v}transformer.resblocks.{i}."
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


def timm_tensors() -> dict:
  oa = {k[len("visual.") :]: a for k, a in openai_tensors().items() if k.startswith("visual.")}
  out = {
    "cls_token": oa.pop("class_embedding")[None, None],
    "pos_embed": oa.pop("positional_embedding")[None],
    "patch_embed.proj.weight": oa.pop("conv1.weight"),
    "head.weight": oa.pop("proj").T,
    "head.bias": np.zeros(8, np.float32),
  }
  swaps = (
    ("transformer.resblocks.", "blocks."),
    ("ln_pre", "norm_pre"),
    ("ln_post", "norm"),
    ("ln_", "norm"),
    ("in_proj_", "qkv."),
    ("out_proj", "proj"),
    ("mlp.c_fc", "mlp.fc1"),
    ("mlp.c_proj", "mlp.fc2"),
  )
  for k, a in oa.items():
    for old, new in swaps:
      k = k.replace(old, new)
    out[k] = a
  return out


LAYOUTS = {
  "hf": lambda: hf_tensors(),
  "hf_prefixed": lambda: hf_tensors("vision_model."),
  "openai": openai_tensors,
  "timm": timm_tensors,
}


def write(tmp_path, tensors: dict, suffix: str = ".safetensors") -> pathlib.Path:
  path = tmp_path / f"ckpt{suffix}"
  if suffix == ".safetensors":  # safetensors writes a non-contiguous array's memory as it lies
    save_file({k: np.ascontiguousarray(a) for k, a in tensors.items()}, str(path))
  else:
    np.savez(path, **tensors)
  return path


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_each_layout_reproduces_the_pytorch_tokens(tmp_path, layout):
  path = write(tmp_path, LAYOUTS[layout](), ".npz" if layout == "timm" else ".safetensors")
  state = clip_vision.load_vision_weights(path, CFG)
  tokens = encode(state, FIXTURE["vision_images"])
  np.testing.assert_allclose(np.asarray(tokens), FIXTURE["vision_tokens"], atol=2e-5)


@pytest.mark.parametrize("layout", ["hf", "openai", "timm"])
def test_one_error_lists_missing_extra_and_misshaped(tmp_path, layout):
  tensors = LAYOUTS[layout]()
  block = {
    "hf": "encoder.layers.1.",
    "openai": "visual.transformer.resblocks.1.",
    "timm": "blocks.1.",
  }[layout]
  dropped = next(k for k in sorted(tensors) if k.startswith(block) and k.endswith("2.bias"))
  del tensors[dropped]
  misshaped = next(
    k for k in sorted(tensors) if k.startswith(block) and "fc" in k and k.endswith("weight")
  )
  tensors[misshaped] = tensors[misshaped][:, :-1]
  extra = block + "attn.extra_scale"
  tensors[extra] = np.ones(3, np.float32)
  with pytest.raises(WeightsMismatchError, match="1 missing, 1 extra, 1 mis-shaped") as err:
    clip_vision.load_vision_weights(write(tmp_path, tensors), CFG, layout=layout.split("_")[0])
  assert err.value.missing == [dropped] and err.value.extra == [extra]
  assert [k for k, _, _ in err.value.misshaped] == [misshaped]
  for name in (dropped, extra, misshaped):
    assert name in str(err.value)


def test_deeper_checkpoint_is_an_error_not_a_truncation(tmp_path):
  with pytest.raises(WeightsMismatchError) as err:
    clip_vision.load_vision_weights(
      write(tmp_path, openai_tensors()),
      VisionConfig(image_size=16, patch_size=8, width=16, depth=1, num_heads=2),
    )
  assert len(err.value.extra) == 12 and not err.value.missing
  assert all(k.startswith("visual.transformer.resblocks.1.") for k in err.value.extra)


def test_unused_tensors_are_reported_and_layout_detected():
  _, report = clip_vision.convert_tensors(openai_tensors(), CFG, "auto", "mem")
  assert report == {
    "layout": "openai",
    "unused": ["logit_scale", "token_embedding.weight", "visual.proj"],
  }
  _, report = clip_vision.convert_tensors(timm_tensors(), CFG, "auto", "mem")
  assert report == {"layout": "timm", "unused": ["head.bias", "head.weight"]}
  with pytest.raises(ValueError, match="cannot tell the layout"):
    clip_vision.convert_tensors({"foo.weight": np.zeros(2)}, CFG, "auto", "mem")


def test_convert_weights_command_writes_our_format(tmp_path, capsys):
  src = write(tmp_path, openai_tensors())
  sets = [
    "--set",
    "image_size=16",
    "--set",
    "patch_size=8",
    "--set",
    "width=16",
    "--set",
    "depth=2",
    "--set",
    "num_heads=2",
  ]
  assert (
    cli.main(["convert-weights", "--input", str(src), "--out", str(tmp_path / "out"), *sets]) == 0
  )
  assert "openai" in capsys.readouterr().out
  converted = tmp_path / "out" / clip_vision.VISION_FILE
  assert META_KEY in read_tensors(converted)
  # The paper variant runs the OpenAI weights with the exact GELU, as the released timm pin does.
  exact = dataclasses.replace(CFG, quick_gelu=False)
  direct = clip_vision.load_vision_weights(src, exact)
  converted_state = clip_vision.load_vision_weights(tmp_path / "out", exact)
  for (p, a), (q, b) in zip(
    nnx.to_flat_state(direct), nnx.to_flat_state(converted_state), strict=True
  ):
    assert p == q
    np.testing.assert_array_equal(np.asarray(a[...]), np.asarray(b[...]))
  with pytest.raises(ValueError, match="was converted for"):
    clip_vision.load_vision_weights(converted, CFG)  # QuickGELU: another model


def test_our_format_is_checked_against_the_abstract_state(tmp_path):
  out, _ = clip_vision.convert_vision_file(write(tmp_path, hf_tensors()), tmp_path / "out", CFG)
  arrays = read_tensors(out)
  del arrays["blocks/1/attn/value/bias"]
  arrays["ln_post/scale"] = np.ones(17, np.float32)
  np.savez(tmp_path / "broken.npz", **arrays)
  with pytest.raises(WeightsMismatchError, match="1 missing, 0 extra, 1 mis-shaped") as err:
    clip_vision.load_vision_weights(tmp_path / "broken.npz", CFG)
  assert err.value.missing == ["blocks/1/attn/value/bias"]


def test_apply_to_writes_in_place_and_checks(tmp_path):
  state = clip_vision.load_vision_weights(write(tmp_path, hf_tensors()), CFG)
  enc = VisionEncoder(CFG, rngs=nnx.Rngs(3))
  clip_vision.apply_to(enc, state)
  np.testing.assert_array_equal(
    np.asarray(enc.pos_embedding[...]), FIXTURE["vision/embeddings.position_embedding.weight"]
  )
  other = VisionEncoder(
    VisionConfig(image_size=16, patch_size=8, width=16, depth=3, num_heads=2), rngs=nnx.Rngs(0)
  )
  with pytest.raises(WeightsMismatchError, match="missing"):
    clip_vision.apply_to(other, state)


def test_pytorch_files(tmp_path):
  path = tmp_path / "ckpt.pt"
  try:
    import torch
  except ImportError:
    path.write_bytes(b"not read")
    with pytest.raises(ImportError, match="needs torch"):
      read_tensors(path)
    return
  torch.save({"state_dict": {k: torch.from_numpy(a) for k, a in openai_tensors().items()}}, path)
  tokens = encode(clip_vision.load_vision_weights(path, CFG), FIXTURE["vision_images"])
  np.testing.assert_allclose(np.asarray(tokens), FIXTURE["vision_tokens"], atol=2e-5)


def test_apply_to_keeps_the_modules_shardings(tmp_path):
  state = clip_vision.load_vision_weights(write(tmp_path, hf_tensors()), CFG)
  enc = VisionEncoder(CFG, rngs=nnx.Rngs(3))
  replicated = NamedSharding(Mesh(np.array(jax.devices()[:1]), ("data",)), PartitionSpec())
  nnx.update(enc, jax.device_put(nnx.state(enc), replicated))
  clip_vision.apply_to(enc, state)
  kernel = enc.blocks[1].attn.query.kernel.get_value()
  assert kernel.sharding == replicated
  np.testing.assert_array_equal(
    np.asarray(kernel), np.asarray(state["blocks"][1]["attn"]["query"]["kernel"][...])
  )
