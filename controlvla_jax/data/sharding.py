"""Per-host NumPy batches -> global jax.Arrays laid out over the mesh.

Every process holds `global_batch_size / process_count` rows (its own episodes, see
pipeline.make_dataset); `jax.make_array_from_process_local_data` stitches those rows into one
global array whose leading (batch) axis is split over `spec`'s mesh axes, without copying any
host's data to another.
"""

from __future__ import annotations

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from controlvla_jax import types

BATCH_SPEC = PartitionSpec(("data", "fsdp"))  # the batch axis over every device of the mesh


def global_batch(batch: types.Batch, mesh: Mesh, spec: PartitionSpec = BATCH_SPEC) -> types.Batch:
  """The global Batch: each leaf [B_local, ...] becomes a jax.Array [B_local * processes, ...].

  Only the leading axis is partitioned (by `spec`, which names that axis' mesh axes); the other
  axes are replicated. None leaves (no object masks) stay None.
  """
  if len(spec) != 1:
    raise ValueError(f"spec must partition the batch axis only, got {spec}")
  sharding = NamedSharding(mesh, spec)
  local = len(sharding.addressable_devices)

  def to_global(x):
    if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(sharding, x.ndim):  # global already
      return x
    if x.shape[0] % local:
      raise ValueError(
        f"a local batch of {x.shape[0]} does not split over this process' "
        f"{local} devices of the mesh"
      )
    return jax.make_array_from_process_local_data(sharding, x)

  return jax.tree.map(to_global, batch)
