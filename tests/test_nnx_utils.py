"""The shared NNX helpers: the abstract module allocates nothing and has the real shapes; a jit
over split state runs the method on the state it is given."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.models import config as mc, policy as policy_lib


def test_abstract_has_the_shapes_of_a_real_module_and_no_arrays():
  cfg = mc.tiny().with_object_branch()
  abstract = nnx.state(nnx_utils.abstract(policy_lib.factory(cfg)), nnx.Param)
  real = nnx.state(policy_lib.create(cfg, jax.random.key(3)), nnx.Param)
  leaves = jax.tree.leaves(abstract)
  assert leaves and all(isinstance(x, jax.ShapeDtypeStruct) for x in leaves)
  shapes = lambda s: {k: (v.shape, v.dtype) for k, v in nnx_utils.flat_state(s).items()}
  assert shapes(abstract) == shapes(real)


class _Scale(nnx.Module):
  def __init__(self):
    self.w = nnx.Param(jnp.full((3,), 2.0))

  def __call__(self, x, *, shift=0.0):
    return self.w[...] * x + shift


def test_module_jit_calls_the_method_on_the_state_it_was_given():
  module = _Scale()
  fn = nnx_utils.module_jit(module.__call__)
  x = jnp.arange(3.0)
  np.testing.assert_array_equal(fn(x, shift=1.0), module(x, shift=1.0))
  module.w[...] = jnp.zeros(3)  # the state holds the module's own Variables
  np.testing.assert_array_equal(fn(x), jnp.zeros(3))
  module.w = nnx.Param(jnp.ones(3))  # a new Variable: split off before, not seen
  np.testing.assert_array_equal(fn(x), jnp.zeros(3))
  with pytest.raises(TypeError):
    nnx_utils.module_jit(_Scale.__call__)  # unbound: no module to split


def test_pure_takes_the_state_as_an_argument():
  graphdef, state = nnx.split(_Scale())
  fn = jax.jit(nnx_utils.pure(graphdef, _Scale.__call__), static_argnames="shift")
  x = jnp.arange(3.0)
  np.testing.assert_array_equal(fn(state, x, shift=1.0), 2.0 * x + 1.0)
  zeros = jax.tree.map(jnp.zeros_like, state)
  np.testing.assert_array_equal(fn(zeros, x), jnp.zeros(3))


def test_init_rngs_hands_out_the_keys_of_nnx_rngs_and_the_same_policy(monkeypatch):
  """InitRngs (the policy constructor's key stream) gives nnx.Rngs(params=key)'s keys in order,
  so a policy built with it has nnx.Rngs' parameters bit for bit."""
  key = jax.random.key(7)
  ours, theirs = nnx_utils.InitRngs(key), nnx.Rngs(params=key)
  for _ in range(5):
    assert np.array_equal(jax.random.key_data(ours.params()), jax.random.key_data(theirs.params()))

  cfg = mc.tiny().with_object_branch()
  built = lambda: nnx_utils.flat_state(nnx.state(policy_lib.ControlVLAPolicy(cfg, key), nnx.Param))
  new = built()
  monkeypatch.setattr(nnx_utils, "InitRngs", lambda k: nnx.Rngs(params=k))
  old = built()
  assert new.keys() == old.keys()
  for path, leaf in new.items():
    assert np.array_equal(nnx_utils.value(leaf), nnx_utils.value(old[path])), path
