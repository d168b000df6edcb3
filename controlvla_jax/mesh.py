"""The one device mesh, with named axes (data, fsdp), and the two layouts on it that every stage
uses: the batch split over all devices, and replication. Parameter sharding rules are in
training/sharding.py; the input pipeline (data/memory.py) places batches with these.
"""

from __future__ import annotations

import jax
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

DATA, FSDP = "data", "fsdp"
BATCH_AXES = (DATA, FSDP)  # the batch is split over every device


def make_mesh(fsdp: int = 1, devices=None) -> Mesh:
  """A (data, fsdp) mesh over all devices (of every process); fsdp must divide the count."""
  devices = jax.devices() if devices is None else devices
  if len(devices) % fsdp:
    raise ValueError(f"fsdp={fsdp} does not divide the {len(devices)} devices")
  shape = (len(devices) // fsdp, fsdp)
  return jax.make_mesh(shape, (DATA, FSDP), axis_types=(AxisType.Auto,) * 2, devices=devices)


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())
