"""Our modules against the released ControlVLA PyTorch modules, on the weights and inputs of
tests/fixtures/released_parity.npz (written by scripts/make_released_parity.py): the
dual-attention decoder layer and the denoiser with the control branch at zero and at non-zero
weights, the object encoder, and the DDIM schedule, step and DDPM forward process."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax.models import (
  config as mc,
  denoiser as denoiser_lib,
  diffusion,
  object_encoder,
  released,
)
from controlvla_jax.models.attention import Memory

FIXTURE = pathlib.Path(__file__).resolve().parent.parent / "fixtures" / "released_parity.npz"
RTOL = 1e-5

# The fixture's sizes: width 32, 4 heads, 2 layers, memory 13 (+ time), 2 objects on 64 px masks.
CFG = mc.PolicyConfig(
  name="released_parity",
  vision=mc.VisionConfig(image_size=32, patch_size=16, width=32, depth=1, num_heads=2),
  denoiser=mc.DenoiserConfig(width=32, depth=2, num_heads=4),
  objects=mc.ObjectEncoderConfig(num_objects=2, norm="none"),
  object_branch=True,
)


@pytest.fixture(scope="module")
def fx():
  with np.load(FIXTURE) as z:
    return {k: z[k] for k in z.files}


def weights(fx, case):
  prefix = f"{case}/w/"
  return {k[len(prefix) :]: v for k, v in fx.items() if k.startswith(prefix)}


def assert_close(ours, theirs, rtol=RTOL):
  """Relative error in the max norm: |ours - theirs|_max <= rtol * |theirs|_max."""
  ours, theirs = np.asarray(ours), np.asarray(theirs)
  assert ours.shape == theirs.shape
  err = np.abs(ours - theirs).max() / np.abs(theirs).max()
  assert err <= rtol, f"relative error {err:.2e}"
  return err


def mapped(fx, case, fill):
  m = released.Mapping(weights(fx, case))
  fill(m)
  return m, m.finish()


@pytest.mark.parametrize("case", ["layer_zero", "layer_live"])
def test_dual_attention_decoder_layer(fx, case):
  d, h = CFG.denoiser.width, CFG.denoiser.num_heads
  layer = denoiser_lib.DecoderLayer(CFG, rngs=nnx.Rngs(params=0))
  m, params = mapped(fx, case, lambda m: released.decoder_layer(m, "", "", d, h, 4 * d, True))
  assert set(m.partial) == {
    "multihead_attn.control_in_proj_weight",
    "multihead_attn.control_in_proj_bias",
  }
  released.load_into(layer, params)
  memory = layer.cross_attn.project_kv(jnp.asarray(fx[f"{case}/in/memory"]))
  control = layer.cross_attn.project_control_kv(jnp.asarray(fx[f"{case}/in/control"]))
  y = layer(jnp.asarray(fx[f"{case}/in/tgt"]), memory=Memory.of(memory), control=Memory.of(control))
  assert_close(y, fx[f"{case}/out"])
  if case == "layer_zero":  # the branch at zero: exactly the layer without it
    plain = layer(jnp.asarray(fx[f"{case}/in/tgt"]), memory=Memory.of(memory))
    np.testing.assert_array_equal(np.asarray(y), np.asarray(plain))


@pytest.mark.parametrize("case", ["denoiser_zero", "denoiser_live"])
def test_denoiser(fx, case):
  model = denoiser_lib.Denoiser(CFG, rngs=nnx.Rngs(params=0))
  m, params = mapped(fx, case, lambda m: released.denoiser(m, "", "", CFG))
  assert m.ignored == {"_dummy_variable": "ModuleAttrMixin's empty device marker"}
  released.load_into(model, params)
  cache = model.encode_memory(
    jnp.asarray(fx[f"{case}/in/cond"]), jnp.asarray(fx[f"{case}/in/control"])
  )
  eps = model(jnp.asarray(fx[f"{case}/in/sample"]), jnp.asarray(fx[f"{case}/in/timestep"]), cache)
  assert_close(eps, fx[f"{case}/out"])


def test_the_live_branch_changes_the_released_output(fx):
  """The two denoiser cases differ only in the control weights: the fixture exercises them."""
  zero, live = weights(fx, "denoiser_zero"), weights(fx, "denoiser_live")
  assert [k for k in zero if not np.array_equal(zero[k], live[k])] == [
    f"decoder.layers.{i}.multihead_attn.control_in_proj_{w}"
    for i in range(2)
    for w in ("weight", "bias")
  ]
  assert np.abs(fx["denoiser_zero/out"] - fx["denoiser_live/out"]).max() > 1e-2


def test_object_encoder(fx):
  enc = object_encoder.ObjectEncoder(CFG.objects, CFG.denoiser.width, rngs=nnx.Rngs(params=0))
  _, params = mapped(fx, "objects", lambda m: released.object_encoder(m, "", "", CFG.objects, 32))
  released.load_into(enc, params)
  masks = fx["objects/in/masks"]
  tokens = enc(jnp.asarray((masks > 0.5).astype(np.uint8)))
  assert_close(tokens, fx["objects/out"])


def test_a_batchnorm_checkpoint_needs_the_folded_norm(fx):
  cfg = mc.ObjectEncoderConfig(num_objects=2)  # norm="group"
  with pytest.raises(ValueError, match="objects.norm=none"):
    released.object_encoder(released.Mapping(weights(fx, "objects")), "", "", cfg, 32)


def test_a_missing_or_extra_tensor_is_named(fx):
  state = weights(fx, "denoiser_live")
  del state["head.bias"]
  state["decoder.layers.9.linear1.weight"] = np.zeros(1)
  m = released.Mapping(state)
  released.denoiser(m, "", "", CFG)
  with pytest.raises(ValueError, match=r"missing \['head.bias'\].*decoder.layers.9.linear1.weight"):
    m.finish()


def test_ddim_schedule_and_update(fx):
  cfg = mc.DiffusionConfig()
  sched = diffusion.Schedule.create(cfg)
  assert_close(sched.alphas_cumprod, fx["ddim/alphas_cumprod"], rtol=1e-6)
  np.testing.assert_array_equal(diffusion.ddim_timesteps(cfg), fx["ddim/timesteps"])
  noisy = sched.add_noise(
    jnp.asarray(fx["ddim/in/x0"]),
    jnp.asarray(fx["ddim/in/noise"]),
    jnp.asarray(fx["ddim/in/t_noise"]),
  )
  assert_close(noisy, fx["ddim/out/noisy"])
  eps_fn = lambda x, t, i: jnp.tanh(0.7 * x + 0.01 * t.astype(jnp.float32))
  x0 = jax.jit(lambda x: diffusion.ddim_sample(eps_fn, x, cfg))(jnp.asarray(fx["ddim/in/x_T"]))
  assert_close(x0, fx["ddim/out/x_0"])
