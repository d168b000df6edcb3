"""The shared NNX helpers: the abstract module allocates nothing and has the real shapes."""

import jax
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.models import config as mc


def test_abstract_has_the_shapes_of_a_real_module_and_no_arrays():
  cfg = mc.tiny().with_object_branch()
  abstract = nnx.state(nnx_utils.abstract(cfg.create), nnx.Param)
  real = nnx.state(cfg.create(jax.random.key(3)), nnx.Param)
  leaves = jax.tree.leaves(abstract)
  assert leaves and all(isinstance(x, jax.ShapeDtypeStruct) for x in leaves)
  shapes = lambda s: {k: (v.shape, v.dtype) for k, v in nnx_utils.flat_state(s).items()}
  assert shapes(abstract) == shapes(real)
