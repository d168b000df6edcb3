"""bfloat16 compute and the attention kernels: the zero-init invariance bitwise in bf16, the bf16
loss and served actions against f32, and jax.nn.dot_product_attention against the einsum path."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax.models import attention, config as mc, policy as policy_lib
from controlvla_jax.training import merge

# The tiny policy with one ViT block on 32 px frames: every module of the full one, faster built.
TINY = mc.tiny(vision=dataclasses.replace(mc.TINY_VISION, image_size=32, depth=1))
BF16 = TINY.replace(compute_dtype="bfloat16")

_JITS = {}


def _jit(model, name, method):
  """`method(model, *args)` jitted once per graph and `name`: the tests that run the same model
  (the same parameters or others) the same way share one compile."""
  graphdef, state = nnx.split(model)
  if (graphdef, name) not in _JITS:
    _JITS[graphdef, name] = jax.jit(lambda s, *a: method(nnx.merge(graphdef, s), *a))
  return lambda *a: _JITS[graphdef, name](state, *a)


def _jit_loss(model):
  return _jit(model, "loss", lambda m, b, r: m.compute_loss(b, r))


def _jit_sample(model):
  return _jit(model, "sample", lambda m, o, r: m.sample_actions(o, r))


def _jit_encode(model):
  """-> (memory, control, the denoiser's cross-attention cache)."""

  def encode(m, obs):
    memory, control = m.encode_observation(obs)
    return memory, control, m.denoiser.encode_memory(memory, control)

  return _jit(model, "encode", encode)


@pytest.fixture(scope="module")
def batch():
  return jax.tree.map(jnp.asarray, BF16.with_object_branch().fake_batch(batch_size=2, seed=3))


@pytest.fixture(scope="module")
def bf16_models():
  pretrained = policy_lib.create(BF16, jax.random.key(0))
  expert = policy_lib.create(BF16.with_object_branch(), jax.random.key(1))
  graphdef, fresh = nnx.split(expert)
  merged, _ = merge.merge_pretrained(fresh, nnx.state(pretrained), policy_lib.OBJECT_BRANCH_PATTERN)
  return pretrained, nnx.merge(graphdef, merged)


def test_bf16_params_stay_f32_and_matmuls_run_in_bf16(bf16_models, batch):
  _, expert = bf16_models
  assert {v.dtype for v in jax.tree.leaves(nnx.state(expert, nnx.Param))} == {
    jnp.dtype(jnp.float32)
  }
  memory, control, cache = _jit_encode(expert)(batch.observation)
  assert memory.dtype == jnp.bfloat16 and control.dtype == jnp.float32  # object encoder: f32
  assert {kv.dtype for kv in jax.tree.leaves(cache)} == {jnp.dtype(jnp.bfloat16)}


def test_bf16_zero_init_invariance_is_bitwise(bf16_models, batch):
  pretrained, expert = bf16_models
  rng = jax.random.key(7)
  base_obs = batch.observation.replace(object_masks=None)
  l_pre = _jit_loss(pretrained)(batch.replace(observation=base_obs), rng)
  l_exp = _jit_loss(expert)(batch, rng)
  assert np.asarray(l_pre).tobytes() == np.asarray(l_exp).tobytes(), (l_pre, l_exp)
  a_pre = _jit_sample(pretrained)(base_obs, rng)
  a_exp = _jit_sample(expert)(batch.observation, rng)
  np.testing.assert_array_equal(np.asarray(a_pre), np.asarray(a_exp))


def test_bf16_control_stream_is_exactly_zero(bf16_models, batch):
  _, expert = bf16_models
  _, _, cache = _jit_encode(expert)(batch.observation)
  layer = expert.denoiser.layers[0].cross_attn
  q = layer.query(jnp.ones((2, BF16.action_horizon, BF16.denoiser.width)))
  kz, vz = cache.control[0]
  assert q.dtype == kz.dtype == vz.dtype == jnp.bfloat16
  assert (
    not np.asarray(kz.astype(jnp.float32)).any() and not np.asarray(vz.astype(jnp.float32)).any()
  )
  out = attention.attend(q, attention.Memory.of(cache.control[0]))
  assert out.dtype == jnp.bfloat16
  assert np.asarray(out.astype(jnp.float32)).tobytes() == np.zeros(out.shape, np.float32).tobytes()


@pytest.mark.parametrize("branch", [False, True])
def test_bf16_loss_is_within_2_percent_of_f32(batch, branch):
  cfg = TINY.with_object_branch() if branch else TINY
  b = batch if branch else batch.replace(observation=batch.observation.replace(object_masks=None))
  f32 = policy_lib.create(cfg, jax.random.key(0))
  bf16 = policy_lib.with_compute_dtype(f32, "bfloat16")
  rng = jax.random.key(5)
  l32, l16 = float(_jit_loss(f32)(b, rng)), float(_jit_loss(bf16)(b, rng))
  assert abs(l16 - l32) <= 0.02 * abs(l32), (l32, l16)
  assert l16 != l32  # the bf16 path is really another computation


def test_dot_product_attention_equals_einsum_function():
  r = np.random.default_rng(0)
  q = jnp.asarray(r.standard_normal((2, 5, 3, 8)), jnp.float32)
  parts = [
    attention.KV(
      jnp.asarray(r.standard_normal((2, s, 3, 8)), jnp.float32),
      jnp.asarray(r.standard_normal((2, s, 3, 8)), jnp.float32),
    )
    for s in (7, 1)
  ]
  mask = jnp.tril(jnp.ones((5, 7), bool))
  for memory, m in (
    (attention.Memory.of(parts[0]), None),
    (attention.Memory.of(parts[0]), mask),
    (attention.Memory.of(*parts), None),
  ):
    ref = attention.attend(q, memory, mask_TxS=m, kernel="einsum")
    out = attention.attend(q, memory, mask_TxS=m, kernel="xla")
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-5, rtol=1e-5)
  assert attention.auto_kernel(jnp.bfloat16) == "einsum"  # the CPU choice (BENCHMARKS.md)


def test_dot_product_attention_policy_equals_einsum_policy(batch):
  """ViT, sampling and the loss (whose dropped-out attention stays on einsum) agree to 1e-5."""
  cfg = TINY.replace(attention="einsum").with_object_branch()
  ein = policy_lib.create(cfg, jax.random.key(0))
  graphdef = nnx.graphdef(
    nnx.eval_shape(lambda: policy_lib.create(cfg.replace(attention="xla"), jax.random.key(0)))
  )
  dpa = nnx.merge(graphdef, nnx.state(ein))
  assert dpa.cfg.attention == "xla"
  rng = jax.random.key(3)
  vision = lambda m: _jit(m, "vision", lambda m, o, r: m.vision(o.image))
  for fn in (_jit_sample, vision):
    np.testing.assert_allclose(
      np.asarray(fn(dpa)(batch.observation, rng)),
      np.asarray(fn(ein)(batch.observation, rng)),
      atol=1e-5,
      rtol=1e-5,
    )
  np.testing.assert_allclose(
    float(_jit_loss(dpa)(batch, rng)), float(_jit_loss(ein)(batch, rng)), rtol=1e-5
  )


def test_bf16_served_actions_are_close_to_f32_served(batch):
  """The bound: normalized actions (in [-1, 1]) within 0.05 of f32's, mean error under 0.01."""
  from controlvla_jax.serving.policy import ServingPolicy, hash_embedder, identity_norm_stats

  cfg = TINY.with_object_branch()
  model = policy_lib.create(cfg, jax.random.key(0))
  serve = lambda dtype: ServingPolicy(
    cfg,
    model,
    identity_norm_stats(cfg),
    hash_embedder(cfg.text_dim),
    crop_scale=0.95,
    compute_dtype=dtype,
  )
  f32, bf16 = serve(None), serve("bfloat16")
  assert (f32.metadata["compute_dtype"], bf16.metadata["compute_dtype"]) == ("float32", "bfloat16")
  errors = []
  for seed in range(4):
    obs = {
      "image": np.asarray(batch.observation.image[seed % 2]),
      "proprio": np.asarray(batch.observation.proprio[seed % 2]),
      "instruction": "pick",
      "object_masks": np.asarray(batch.observation.object_masks[seed % 2]),
    }
    a32, _ = f32.infer(f32.prepare(obs), seed)
    a16, _ = bf16.infer(bf16.prepare(obs), seed)
    errors.append(np.abs(a16 - a32))
  errors = np.stack(errors)
  assert errors.max() <= 0.05 and errors.mean() <= 0.01, (errors.max(), errors.mean())
