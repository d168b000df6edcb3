"""Per-host shards are disjoint and cover the data; per-host batches become global jax.Arrays."""

import os
import subprocess
import sys
import textwrap

import pytest

from controlvla_jax.data import pipeline


def test_host_shards_are_disjoint_and_cover_the_data(make_cfg, helpers):
  cfg = make_cfg("relative_10d")
  everything = set(helpers.windows_by_key(cfg))
  for count in (2, 3):  # with 3 hosts, the last reads only skipped episodes (next test)
    shards = [
      set(helpers.windows_by_key(cfg, process_index=i, process_count=count)) for i in range(2)
    ]
    assert all(shards) and not shards[0] & shards[1]
    assert shards[0] | shards[1] == everything
  assert len(everything) == 7 + 5  # one window per step (commanded targets): T = 7 and 5


def test_a_host_without_usable_episodes_says_so(make_cfg):
  windows, _ = pipeline.window_stream(
    make_cfg("droid_7d"), train=False, process_index=2, process_count=3
  )
  with pytest.raises(ValueError, match="no usable windows") as e:
    list(windows)
  assert "non_finite 1" in str(e.value) and "not_success 1" in str(e.value)


def test_per_host_batch_size(make_cfg, helpers):
  with pipeline.make_dataset(
    make_cfg("droid_7d", batch_size=4),
    helpers.wide_stats("droid_7d"),
    helpers.fake_embed(),
    train=True,
    process_index=1,
    process_count=2,
  ) as it:
    b = next(it)
  assert b.actions.shape[0] == 2 and b.observation.image.shape[0] == 2


_GLOBAL = textwrap.dedent("""
  import numpy as np, jax
  from jax.sharding import AxisType, PartitionSpec as P
  from controlvla_jax import types
  from controlvla_jax.data import sharding
  mesh = jax.make_mesh((4, 2), ("data", "fsdp"), axis_types=(AxisType.Auto,) * 2)
  r = np.random.default_rng(0)
  obs = types.Observation(image=r.integers(0, 255, (8, 2, 4, 4, 3), dtype=np.uint8),
                          proprio=r.normal(size=(8, 2, 7)).astype(np.float32),
                          text_embedding=r.normal(size=(8, 5)).astype(np.float32))
  local = types.Batch(obs, r.normal(size=(8, 4, 7)).astype(np.float32), np.zeros((8, 4), bool))
  g = sharding.global_batch(local, mesh)
  assert g.observation.object_masks is None
  for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(local), strict=True):
    assert isinstance(a, jax.Array) and a.shape == b.shape
    assert a.sharding.spec == P(("data", "fsdp")) and len(a.addressable_shards) == 8
    assert {s.data.shape[0] for s in a.addressable_shards} == {1}
    np.testing.assert_array_equal(np.asarray(a), b)
  try:
    sharding.global_batch(jax.tree.map(lambda x: x[:6], local), mesh)
  except ValueError as e:
    assert "does not split" in str(e)
  else:
    raise AssertionError("6 rows over 8 devices must fail")
  print("OK")
""")


def test_global_batch_on_eight_devices():
  flags = (
    os.environ.get("CONTROLVLA_TEST_XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
  )
  env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
  out = subprocess.run(
    [sys.executable, "-c", _GLOBAL], env=env, capture_output=True, text=True, timeout=120
  )
  assert out.returncode == 0 and out.stdout.strip().endswith("OK"), out.stderr[-3000:]
