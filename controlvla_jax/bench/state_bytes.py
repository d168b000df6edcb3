"""Bytes, not seconds: optimizer state by fine-tuning mode, and parameters per device under FSDP.

Optimizer-state bytes come from `jax.eval_shape` of the real train state (nothing allocated).
The FSDP figure needs 8 devices, so it runs in a subprocess with 8 fake CPU devices, creates the
parameters already sharded (`jit(init, out_shardings)`) and reads the bytes one device holds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np

from controlvla_jax import config as config_lib
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.models.config import PolicyConfig


def tree_bytes(tree) -> int:
  return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))


def optimizer_state_bytes(model: PolicyConfig) -> dict:
  """AdamW state of the object-branch policy in `branch` vs `full` fine-tuning."""
  from controlvla_jax.training import sharding, state as state_lib

  out = {}
  for mode in ("branch", "full"):
    cfg = config_lib.ExperimentConfig(
      model=model.with_object_branch(), finetune=config_lib.FinetuneConfig(mode=mode)
    )
    setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
    abstract = state_lib.abstract_state(cfg, setup)
    out[mode] = {
      "opt_state_bytes": tree_bytes(abstract.opt_state),
      "trainable_bytes": tree_bytes(abstract.trainable),
      "floor_bytes": 2 * tree_bytes(abstract.trainable),
    }  # AdamW: mu and nu
  out["ratio"] = out["full"]["opt_state_bytes"] / out["branch"]["opt_state_bytes"]
  out["config"] = model.name
  return out


def _fsdp_worker(variant: str) -> dict:
  """In the 8-device subprocess: per-device bytes of the policy's parameters, created already
  sharded on a (1, 8) FSDP mesh and on an (8, 1) data-parallel (replicated) one."""
  from flax import nnx

  from controlvla_jax import nnx_utils
  from controlvla_jax.models import config as mc
  from controlvla_jax.training import sharding

  model = mc.VARIANTS[variant]()
  abstract = nnx.state(nnx_utils.abstract(policy_lib.factory(model)), nnx.Param)
  out = {}
  for name, fsdp in (("fsdp", len(jax.devices())), ("replicated", 1)):
    mesh = sharding.make_mesh(fsdp)
    shardings = sharding.param_sharding(abstract, mesh, config_lib.TrainConfig().fsdp_min_size)
    params = jax.jit(
      lambda k: nnx.state(policy_lib.create(model, k), nnx.Param), out_shardings=shardings
    )(jax.random.key(0))
    out[name] = {
      "devices": len(jax.devices()),
      "fsdp": fsdp,
      "per_device_bytes": sharding.per_device_bytes(params),
      "total_bytes": tree_bytes(abstract),
    }
    del params
  return out


def fsdp_bytes(variant: str = "paper", devices: int = 8) -> dict:
  """Per-device parameter bytes under FSDP and replicated, and the floor (total / devices)."""
  env = {
    **os.environ,
    "JAX_PLATFORMS": "cpu",
    "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
  }
  code = (
    f"import json; from controlvla_jax.bench import state_bytes; "
    f"print('RESULT', json.dumps(state_bytes._fsdp_worker({variant!r})))"
  )
  proc = subprocess.run(
    [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
  )
  lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
  if proc.returncode or not lines:
    raise RuntimeError(f"the {devices}-device worker failed:\n{proc.stderr[-2000:]}")
  out = json.loads(lines[-1][len("RESULT ") :])
  total = out["replicated"]["total_bytes"]
  out["floor_bytes"] = total / devices
  out["ratio"] = out["replicated"]["per_device_bytes"] / out["fsdp"]["per_device_bytes"]
  out["config"] = variant
  return out
