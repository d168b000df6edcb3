"""Pre-training starts from converted CLIP weights when `model.vision.weights` names them."""

import pathlib

import numpy as np
from safetensors.numpy import save_file

from controlvla_jax import config as config_lib
from controlvla_jax.models.config import VisionConfig
from controlvla_jax.nnx_utils import flat_state
from controlvla_jax.training import sharding, state as state_lib, trainer
from controlvla_jax.weights import clip_vision

FIXTURE = pathlib.Path(__file__).parent.parent / "fixtures" / "clip_reference.npz"
VISION = VisionConfig(image_size=16, patch_size=8, width=16, depth=2, num_heads=2)


def test_init_params_take_the_converted_vision_weights(tmp_path):
  ref = np.load(FIXTURE)
  hf = {
    k[len("vision/") :]: np.ascontiguousarray(ref[k]) for k in ref.files if k.startswith("vision/")
  }
  save_file(hf, str(tmp_path / "clip.safetensors"))
  out, _ = clip_vision.convert_vision_file(
    tmp_path / "clip.safetensors", tmp_path / "converted", VISION, "hf"
  )
  cfg = config_lib.get("tiny", [f"train.workdir={tmp_path / 'run'}"])
  cfg = config_lib.override(
    cfg,
    [
      f"model.vision.{k}={v}"
      for k, v in dict(
        image_size=16, patch_size=8, width=16, depth=2, num_heads=2, weights=str(out)
      ).items()
    ],
  )
  setup = state_lib.build(cfg, "pretrain", sharding.make_mesh(1))
  fresh = state_lib.init_params(cfg, setup)
  params = trainer.with_vision_weights(cfg, fresh)
  values = lambda state: {k: v[...] for k, v in flat_state(state).items()}
  loaded, got = values(clip_vision.load_vision_weights(out, cfg.model.vision)), values(params)
  assert {k[len("vision/") :] for k in got if k.startswith("vision/")} == set(loaded)
  for k, v in loaded.items():
    np.testing.assert_array_equal(np.asarray(got["vision/" + k]), np.asarray(v))
  # Everything outside the vision encoder keeps its init.
  fresh_flat = values(fresh)
  np.testing.assert_array_equal(
    np.asarray(got["denoiser/head/kernel"]), np.asarray(fresh_flat["denoiser/head/kernel"])
  )
  assert not np.array_equal(
    np.asarray(fresh_flat["vision/pos_embedding"]), np.asarray(got["vision/pos_embedding"])
  )


def test_init_params_of_only_the_object_branch_equal_the_full_init():
  """A fine-tune from a pre-trained run creates only the object branch (the rest is shapes that
  the checkpoint fills): those leaves are bitwise the full initialization's, every other leaf is
  its shape and dtype, and nothing is left out."""
  import jax

  from controlvla_jax.models import policy as policy_lib

  cfg = config_lib.get("tiny_finetune")
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  full = flat_state(state_lib.init_params(cfg, setup))
  part = flat_state(state_lib.init_params(cfg, setup, only=policy_lib.OBJECT_BRANCH_PATTERN))
  assert set(part) == set(full)
  new = {k for k in full if policy_lib.OBJECT_BRANCH_PATTERN.search(k)}
  assert any(k.startswith("object_encoder/") for k in new) and any("key_z" in k for k in new)
  for k, leaf in part.items():
    v, ref = leaf.get_value(), full[k].get_value()
    if k in new:
      assert isinstance(v, jax.Array), k
      np.testing.assert_array_equal(np.asarray(v), np.asarray(ref), err_msg=k)
    else:
      assert isinstance(v, jax.ShapeDtypeStruct), k
      assert (v.shape, v.dtype) == (ref.shape, ref.dtype), k
