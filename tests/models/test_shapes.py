"""Shapes of every component for the tiny and the paper configs (jax.eval_shape: nothing allocated),
and the paper's parameter counts."""

import jax
import jax.numpy as jnp
import pytest

from controlvla_jax.models import config as mc, param_counts, policy as policy_lib


def _forward(cfg: mc.PolicyConfig, b: int, key):
  """Every component's output, through the policy's own methods."""
  model = policy_lib.create(cfg, key)
  obs = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), cfg.inputs_spec(b))
  memory, control = model.encode_observation(obs)
  cache = model.denoiser.encode_memory(memory, control)
  x = jnp.zeros((b, cfg.action_horizon, cfg.action_dim))
  return {
    "vision": model.vision(obs.image),
    "memory": memory,
    "control": control,
    "kv": cache.memory[0].key,
    "eps": model.denoiser(x, jnp.zeros((b,), jnp.int32), cache),
    "actions": model.sample_actions(obs, key),
  }


@pytest.mark.parametrize("variant", ["tiny", "paper"])
@pytest.mark.parametrize("branch", [False, True])
def test_component_shapes(variant, branch):
  cfg = mc.VARIANTS[variant]()
  if branch:
    cfg = cfg.with_object_branch()
  b = 2
  key = jax.random.key(0)
  # Traced only: nothing is allocated (the tiny policy really runs in the other model tests).
  out = jax.eval_shape(lambda k: _forward(cfg, b, k), key)
  shape = lambda x: tuple(x.shape)
  v, d = cfg.vision, cfg.denoiser.width
  assert shape(out["vision"]) == (b, cfg.obs_horizon, v.num_tokens, v.width)
  assert shape(out["memory"]) == (b, cfg.memory_length - 1, d)  # the time token comes per step
  if branch:
    assert shape(out["control"]) == (b, cfg.control_length - 1, d)
  else:
    assert out["control"] is None
  heads = cfg.denoiser.num_heads
  assert shape(out["kv"]) == (b, cfg.memory_length - 1, heads, d // heads)
  assert shape(out["eps"]) == (b, cfg.action_horizon, cfg.action_dim)
  assert shape(out["actions"]) == (b, cfg.action_horizon, cfg.action_dim)


def test_paper_memory_layout():
  cfg = mc.paper()
  assert cfg.vision.num_tokens == 197
  assert cfg.memory_length == 2 * 197 + 2 * 4 + 2  # frames, 4 proprio keys per frame, text, time
  assert cfg.with_object_branch().control_length == 2 * 2 + 1  # current frame's objects, time


def test_paper_parameter_counts():
  counts = param_counts.count_by_component(mc.paper().with_object_branch())
  assert abs(counts["denoiser"] - 28.3e6) / 28.3e6 < 0.10
  assert abs(counts["vision encoder"] - 86e6) / 86e6 < 0.10
  # Live K_z, V_z: 3 layers x 2 x (768 x 768 + 768) = 3.54M (the released packed projection
  # holds a dead Q third more: 5.31M, the paper's "~5M").
  assert counts[param_counts.CONTROL_KV] == 3 * 2 * (768 * 768 + 768)
  assert param_counts.branch_params(mc.paper().with_object_branch()) == sum(
    n for k, n in counts.items() if k.startswith("object")
  )
