"""`action_prefix`: hard prefixes are kept, soft ones pull the overlap, none changes nothing."""

import copy
import dataclasses

import jax
import numpy as np
from flax import nnx
from websockets.sync.client import connect

from controlvla_client import PolicyClient, wire
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.serving import prefix as prefix_lib

D = 6  # prefix length


def _prefix(cfg, d: int = D) -> np.ndarray:
  """A smooth made-up continuation, float32 [d, D_a], inside the identity statistics' range."""
  t = np.linspace(0.0, 1.0, d)[:, None]
  return (0.6 * np.sin(3 * t + np.arange(cfg.action_dim)) * 0.8).astype(np.float32)


def _served(policy, obs, seed, prefix=None):
  return policy.infer(policy.prepare(obs, prefix), seed)[0]


def test_a_hard_prefix_is_kept_within_1e_4_after_unnormalization(policy, cfg, make_obs):
  stats = policy.norm_stats
  scaled = copy.copy(policy)  # the same compiled sampler with statistics that are not the identity
  scaled.norm_stats = dataclasses.replace(
    stats,
    actions=dataclasses.replace(
      stats.actions, min=np.full(cfg.action_dim, -0.5), max=np.full(cfg.action_dim, 3.0)
    ),
  )
  want = 1.2 + _prefix(cfg)
  spec = prefix_lib.PrefixRequest(want, "hard", D)
  actions = _served(scaled, make_obs(), 4, spec)
  np.testing.assert_allclose(actions[:D], want, atol=1e-4, rtol=0)
  free = _served(scaled, make_obs(), 4)
  assert np.abs(free[:D] - want).max() > 0.1  # the sampler would not have chosen it alone


def test_soft_guidance_moves_the_overlap_toward_the_prefix(policy, cfg, make_obs):
  want = _prefix(cfg, 10)
  for seed in (1, 2, 3):
    free = _served(policy, make_obs(), seed)
    soft = _served(policy, make_obs(), seed, prefix_lib.PrefixRequest(want, "soft", 4))
    assert np.abs(soft[:10] - want).mean() < 0.5 * np.abs(free[:10] - want).mean()
    assert np.isfinite(soft).all() and np.abs(soft).max() <= 1.0 + 1e-6


def test_no_prefix_gives_bitwise_the_unconditioned_sampler(policy, cfg, make_obs):
  graphdef, state = nnx.split(policy_lib.create(cfg, jax.random.key(0)))
  old = jax.jit(lambda st, o, s: nnx.merge(graphdef, st).sample_actions(o, jax.random.key(s)))
  prepared = policy.prepare(make_obs())
  obs = cfg.fake_obs().replace(
    image=prepared.image[None],
    proprio=prepared.proprio[None],
    text_embedding=policy._embed(prepared.instruction),
    object_masks=prepared.object_masks[None],
  )
  want = policy.norm_stats.unnormalize_actions(np.asarray(old(state, obs, np.uint32(9)))[0])
  np.testing.assert_array_equal(policy.infer(prepared, 9)[0], want)


def test_soft_weights_hold_the_frozen_part_and_decay_over_the_rest():
  w = prefix_lib.soft_weights(length=8, frozen=3, horizon=16)
  assert w[:3].tolist() == [1, 1, 1] and (w[8:] == 0).all()
  assert (np.diff(w[3:8]) < 0).all() and 0 < w[7] < w[3] < 1


def test_a_prefix_over_the_wire(server, cfg, make_obs):
  want = _prefix(cfg)
  with PolicyClient(server.url) as client:
    hard = client.infer(make_obs(), seed=5, action_prefix=want, prefix_mode="hard")
    soft = client.infer(make_obs(), seed=5, action_prefix=want)  # soft is the default
    free = client.infer(make_obs(), seed=5)
  np.testing.assert_allclose(hard["actions"][:D], want, atol=1e-4, rtol=0)
  assert np.abs(soft["actions"][:D] - want).mean() < np.abs(free["actions"][:D] - want).mean()


BAD = {
  "too long": {"action_prefix": np.zeros((16, 10), np.float32)},
  "empty": {"action_prefix": np.zeros((0, 10), np.float32)},
  "wrong dim": {"action_prefix": np.zeros((4, 7), np.float32)},
  "one action": {"action_prefix": np.zeros(10, np.float32)},
  "float64": {"action_prefix": np.zeros((4, 10), np.float64)},
  "not an array": {"action_prefix": [[0.0] * 10] * 4},
  "nan": {"action_prefix": np.full((4, 10), np.nan, np.float32)},
  "inf": {"action_prefix": np.full((4, 10), np.inf, np.float32)},
  "bad mode": {"action_prefix": np.zeros((4, 10), np.float32), "prefix_mode": "medium"},
  "frozen too large": {"action_prefix": np.zeros((4, 10), np.float32), "prefix_frozen": 5},
  "frozen not int": {"action_prefix": np.zeros((4, 10), np.float32), "prefix_frozen": 1.5},
  "frozen with hard": {
    "action_prefix": np.zeros((4, 10), np.float32),
    "prefix_mode": "hard",
    "prefix_frozen": 2,
  },
  "mode alone": {"prefix_mode": "hard"},
}


def test_bad_prefixes_are_invalid_observations_and_the_connection_keeps_serving(server, make_obs):
  with connect(server.url, compression=None, proxy=None, max_size=2**22) as conn:
    wire.unpack(conn.recv(timeout=10))  # metadata
    for name, fields in BAD.items():
      conn.send(wire.pack({"observation": make_obs(), "seed": 0, **fields}))
      reply = wire.unpack(conn.recv(timeout=10))
      assert reply.get("error", {}).get("type") == "InvalidObservation", (name, reply)
      conn.send(wire.pack({"observation": make_obs(), "seed": 0}))
      assert wire.unpack(conn.recv(timeout=10))["actions"].shape == (16, 10), name


def test_warmup_compiles_the_prefix_modes_asked_for_and_a_later_one_on_its_first_request(
  policy, cfg, make_obs, monkeypatch
):
  """`warmup(prefix_modes=())` (an evaluation whose broker never sends a prefix) runs the
  sampler for no prefix only; the default runs every mode of the wire; a prefix request after a
  warmup without its mode is still served (compiled then)."""
  import pytest

  class Spy:
    def __init__(self, real):
      self.real, self.modes = real, set()

    def __call__(self, inputs, text, seeds, mode):
      self.modes.add(mode)
      return self.real(inputs, text, seeds, mode)

    def __getattr__(self, name):
      return getattr(self.real, name)

  spy = Spy(policy._sampler)
  monkeypatch.setattr(policy, "_sampler", spy)
  policy.warmup(prefix_modes=())
  assert spy.modes == {None}
  spy.modes.clear()
  policy.warmup(prefix_modes=("hard",))
  assert spy.modes == {None, "hard"}
  spy.modes.clear()
  policy.warmup()
  assert spy.modes == {None, *prefix_lib.MODES}
  with pytest.raises(ValueError, match="unknown prefix modes"):
    policy.warmup(prefix_modes=("medium",))
  spy.modes.clear()
  actions = _served(policy, make_obs(), 0, prefix_lib.PrefixRequest(_prefix(cfg), "soft", 4))
  assert spy.modes == {"soft"} and np.isfinite(actions).all()
