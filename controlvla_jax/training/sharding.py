"""One mesh with named axes (data, fsdp), and the rules that place parameters and batches on it.

Parameters are created already sharded: `jax.eval_shape` gives the abstract state, `param_sharding`
maps it to NamedShardings, and `jit(init, out_shardings=...)` materializes each shard where it
lives. FSDP splits a large tensor along its largest dimension divisible by the fsdp axis size;
small tensors (norms, biases) are replicated, where sharding would cost more than it saves.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

# The mesh itself lives one level down, so the input pipeline can lay batches out on it too.
from controlvla_jax.mesh import BATCH_AXES, DATA, FSDP, batch_sharding, make_mesh, replicated  # noqa: F401


def leaf_spec(shape: tuple[int, ...], fsdp_size: int, min_size: int) -> P:
  """FSDP rule for one tensor: shard its largest divisible dimension, else replicate."""
  if fsdp_size == 1 or int(np.prod(shape)) < min_size:
    return P()
  for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):
    if shape[dim] % fsdp_size == 0:
      spec = [None] * len(shape)
      spec[dim] = FSDP
      return P(*spec)
  return P()


def param_sharding(abstract_tree, mesh: Mesh, min_size: int = 2**16):
  """NamedShardings for every array leaf of an (abstract) pytree of parameters or optimizer
  state; tensors of fewer than `min_size` elements are replicated."""
  fsdp_size = mesh.shape[FSDP]
  return jax.tree.map(
    lambda x: NamedSharding(mesh, leaf_spec(tuple(x.shape), fsdp_size, min_size)), abstract_tree
  )


def per_device_bytes(tree) -> int:
  """Bytes of `tree` held by the first addressable device (the FSDP saving, measured)."""
  device = jax.local_devices()[0]
  total = 0
  for leaf in jax.tree.leaves(tree):
    for shard in leaf.addressable_shards:
      if shard.device == device:
        total += shard.data.nbytes
  return total
