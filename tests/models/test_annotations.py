"""The shape annotations of the public model functions, checked at trace time (jaxtyping +
beartype, under jax.eval_shape: nothing allocated). The model runs them unchecked: no function
is decorated, so the check is applied here, per call."""

import jax
import jax.numpy as jnp
import pytest
from beartype import beartype
from jaxtyping import TypeCheckError, jaxtyped

from controlvla_jax import keys
from controlvla_jax.models import config as mc, policy as policy_lib
from controlvla_jax.models.denoiser import Denoiser

Policy = policy_lib.ControlVLAPolicy


def checked(fn):
  return jaxtyped(typechecker=beartype)(fn)


def _setup(cfg: mc.PolicyConfig, b: int):
  model = policy_lib.create(cfg, jax.random.key(0))
  batch = jax.tree.map(jnp.asarray, cfg.fake_batch(b))
  return model, batch, batch.observation


def _every_function(cfg: mc.PolicyConfig, b: int = 2):
  model, batch, obs = _setup(cfg, b)
  key, keys_B = jax.random.key(1), keys.per_sample(jax.random.key(1), b)
  tokens = checked(type(model.vision).__call__)(model.vision, obs.image)
  memory, control = checked(Policy.encode_observation)(model, obs)
  losses = [checked(Policy.compute_loss)(model, batch, k) for k in (key, keys_B)]
  actions = checked(Policy.sample_actions)(model, obs, key)
  noise = jnp.zeros_like(batch.actions)
  chunk = checked(policy_lib.sample_chunk)(model.denoiser, memory, control, noise)
  cache = model.denoiser.encode_memory(memory, control)
  eps = checked(Denoiser.__call__)(model.denoiser, noise, jnp.full((b,), 3), cache, rng=keys_B)
  loss = checked(Denoiser.loss)(
    model.denoiser, batch.actions, batch.action_is_pad, memory, control, keys_B
  )
  return tokens, actions, chunk, eps, [loss, *losses]


@pytest.mark.parametrize(
  "cfg",
  [
    mc.tiny(),
    mc.tiny().with_object_branch(),
    mc.sim().with_object_branch(),  # the conv encoder
    mc.tiny(compute_dtype="bfloat16").with_object_branch(),
  ],
  ids=["tiny", "tiny_branch", "sim_conv_branch", "tiny_bf16_branch"],
)
def test_the_public_functions_fit_their_annotations(cfg):
  tokens, actions, chunk, eps, losses = jax.eval_shape(lambda: _every_function(cfg))
  assert tokens.shape[:2] == (2, cfg.obs_horizon) and tokens.dtype == jnp.float32
  assert actions.shape == chunk.shape == eps.shape == (2, cfg.action_horizon, cfg.action_dim)
  assert all(x.shape == () and x.dtype == jnp.float32 for x in losses)


def _refused(fn):
  with pytest.raises(TypeCheckError):
    jax.eval_shape(fn)


def test_mismatched_arguments_are_refused():
  cfg = mc.tiny().with_object_branch()

  def chunk_of_another_batch():  # noise of 3 rows for memory of 2
    model, batch, obs = _setup(cfg, 2)
    memory, control = model.encode_observation(obs)
    noise = jnp.zeros((3, cfg.action_horizon, cfg.action_dim))
    checked(policy_lib.sample_chunk)(model.denoiser, memory, control, noise)

  def loss_with_a_short_pad_mask():
    model, batch, obs = _setup(cfg, 2)
    memory, control = model.encode_observation(obs)
    checked(Denoiser.loss)(
      model.denoiser, batch.actions, batch.action_is_pad[:, 1:], memory, control, jax.random.key(0)
    )

  def float_pixels(wrap):
    model, _, obs = _setup(cfg, 2)
    return wrap(type(model.vision).__call__)(model.vision, obs.image.astype(jnp.float32))

  _refused(chunk_of_another_batch)
  _refused(loss_with_a_short_pad_mask)
  _refused(lambda: float_pixels(checked))
  jax.eval_shape(lambda: float_pixels(lambda f: f))  # unchecked where nothing applies the check
