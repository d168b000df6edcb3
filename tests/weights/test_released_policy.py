"""The released ControlVLA policy end to end against ours: its state dict (every tensor mapped,
the config read from the shapes) and its `predict_action` on fixed observations and noise, from
tests/fixtures/released_checkpoint.ckpt and released_parity.npz (scripts/make_released_parity.py)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from controlvla_jax import types
from controlvla_jax.models import policy as policy_lib, released
from controlvla_jax.weights import released_policy

FIXTURE = pathlib.Path(__file__).resolve().parent.parent / "fixtures" / "released_parity.npz"


@pytest.fixture(scope="module")
def fx():
  with np.load(FIXTURE) as z:
    return {k: z[k] for k in z.files if k.startswith("policy/")}


@pytest.fixture(scope="module")
def state():
  """The released policy's state dict, from the checkpoint its workspace saved."""
  pytest.importorskip("torch")
  from controlvla_jax.commands import import_released

  return import_released.read_checkpoint(FIXTURE.parent / "released_checkpoint.ckpt").state


def test_config_from_the_shapes(state):
  cfg = released_policy.infer_config(state, num_heads=4, vision_heads=2)
  assert (cfg.obs_horizon, cfg.action_horizon, cfg.action_dim) == (2, 16, 10)
  assert cfg.proprio_keys == (3, 6, 6, 1) and cfg.proprio_dim == 16 and cfg.text_dim == 24
  assert (cfg.vision.image_size, cfg.vision.patch_size, cfg.vision.width, cfg.vision.depth) == (
    32,
    16,
    32,
    1,
  )
  assert (cfg.denoiser.width, cfg.denoiser.depth) == (32, 2)
  assert cfg.object_branch and cfg.objects.num_objects == 2 and cfg.objects.norm == "none"
  assert cfg.memory_length == state["model.cond_pos_emb"].shape[1]


def test_predict_action_matches(fx, state):
  cfg = released_policy.infer_config(state, num_heads=4, vision_heads=2)
  err = _action_error(fx, state, cfg)
  assert err < 1e-5, err


def _action_error(fx, state, cfg) -> float:
  """Max error of our sampled chunk against the released predict_action, relative to its max."""
  params, mapping = released_policy.policy_params(state, cfg)
  assert any(k.startswith("normalizer.") for k in mapping.ignored)
  model = policy_lib.create(cfg, jax.random.key(0))
  released.load_into(model, params)
  norm = released_policy.normalizer(state)
  keys = released_policy.low_dim_keys(state)
  proprio = np.concatenate([fx[f"policy/in/{k}"] * norm[k][0] + norm[k][1] for k in keys], -1)
  masks = fx["policy/in/masks"].astype(np.uint8)
  b = masks.shape[0]
  obs = types.Observation(
    image=jnp.asarray(fx["policy/in/pixels"]),
    proprio=jnp.asarray(proprio, jnp.float32),
    text_embedding=jnp.asarray(np.broadcast_to(fx["policy/in/text_feature"], (b, cfg.text_dim))),
    object_masks=jnp.asarray(np.stack([np.zeros_like(masks), masks], 1)),
  )  # T_o = 2 frames
  memory, control = model.encode_observation(obs)
  x0 = policy_lib.sample_chunk(model.denoiser, memory, control, jnp.asarray(fx["policy/in/noise"]))
  scale, offset = norm["action"]
  action = (np.asarray(x0) - offset) / scale
  want = fx["policy/out/action"]
  return float(np.abs(action - want).max() / np.abs(want).max())


def test_a_tensor_too_many_or_too_few_is_refused_by_name(state):
  cfg = released_policy.infer_config(state, num_heads=4, vision_heads=2)
  broken = dict(state)
  del broken["model.head.bias"]
  broken["model.decoder.layers.0.extra.weight"] = np.zeros(3)
  with pytest.raises(
    ValueError, match=r"missing \['model.head.bias'\].*model.decoder.layers.0.extra.weight"
  ):
    released_policy.policy_params(broken, cfg)


def test_released_vit_activation(fx, state):
  """Imported released ViTs run the exact GELU (the released timm 0.9.7 pin builds
  vit_base_patch16_clip_224.openai with nn.GELU), the paper config gives the OpenAI weights the
  same, and the fixture (made with timm's own VisionTransformer) tells the two apart: the same
  weights with QuickGELU miss the released actions."""
  import dataclasses

  from controlvla_jax.models import config as mc

  cfg = released_policy.infer_config(state, num_heads=4, vision_heads=2)
  assert cfg.vision.quick_gelu is False and mc.paper().vision.quick_gelu is False
  errors = {}
  for quick in (False, True):
    c = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, quick_gelu=quick))
    errors[quick] = _action_error(fx, state, c)
  assert errors[False] < 1e-5, errors
  assert errors[True] > 100 * errors[False], errors
