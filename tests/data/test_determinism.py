"""Same config and seed, same batches, bit for bit, whatever the thread schedule; the choices
are keyed by their place in the stream, so another seed or another host draws others."""

import itertools

import numpy as np
import pytest

from controlvla_jax.data import pipeline, randomness


def _cfg(helpers, droidlike_dir, **data):
  data = {"batch_size": 6, "shuffle_buffer": 20, "repeat_frame_prob": 0.5, **data}
  return helpers.build_cfg(
    droidlike_dir, "relative_10d", object_branch=True, name="droidlike", **data
  )


def _bytes(batches) -> list[bytes]:
  return [
    b"".join(
      np.ascontiguousarray(x).tobytes()
      for x in (
        b.observation.image,
        b.observation.object_masks,
        b.observation.proprio,
        b.observation.text_embedding,
        b.actions,
        b.action_is_pad,
      )
    )
    for b in batches
  ]


def _take(cfg, helpers, n, **kw):
  with pipeline.make_dataset(
    cfg,
    helpers.wide_stats("relative_10d"),
    helpers.fake_embed(),
    train=True,
    process_index=kw.get("pi", 0),
    process_count=kw.get("pc", 1),
  ) as it:
    return _bytes(itertools.islice(it, n))


def test_same_seed_same_batches_whatever_the_worker_count(helpers, droidlike_dir):
  # 8 batches of 6 run through pools of ~20 windows and into the second pass over the data.
  one = _take(_cfg(helpers, droidlike_dir, workers=1), helpers, 8)
  assert _take(_cfg(helpers, droidlike_dir, workers=3), helpers, 8) == one
  assert _take(_cfg(helpers, droidlike_dir, workers=3), helpers, 8) == one
  assert len(set(one)) == 8
  other = _take(_cfg(helpers, droidlike_dir, workers=3, seed=1), helpers, 8)
  assert not set(other) & set(one)


def test_hosts_draw_their_own_streams(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir)
  a = _take(cfg, helpers, 2, pi=0, pc=2)
  b = _take(cfg, helpers, 2, pi=1, pc=2)
  assert a == _take(cfg, helpers, 2, pi=0, pc=2) and not set(a) & set(b)


def test_the_fast_switch_still_gives_whole_batches(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir, deterministic=False, workers=2)
  with pipeline.make_dataset(
    cfg,
    helpers.wide_stats("relative_10d"),
    helpers.fake_embed(),
    train=True,
    process_index=0,
    process_count=1,
  ) as it:
    b = next(it)
  assert b.observation.image.shape == (6, 2, 16, 16, 3) and it.position()["index"] >= 6


def test_an_out_of_order_window_never_moves_the_position_back():
  from controlvla_jax.data import position as position_lib, rlds

  ids = ["a[train]", "b[train]"]
  pool = rlds.Location(0, 0, 0)

  def window(index, source, offset):
    return {"index": index, "source": source, "offset": offset, "pool_size": 10, "pool": pool}

  # the stream's windows 0..4: a a b a b; they finish as 1 3 0 4 2
  stream = [window(0, 0, 0), window(1, 0, 1), window(2, 1, 0), window(3, 0, 2), window(4, 1, 1)]
  in_order = position_lib.start(ids, 0, 1)
  for w in stream:
    position_lib.advance(in_order, ids, w)
  out_of_order, furthest = position_lib.start(ids, 0, 1), {}
  for i in (1, 3, 0, 4, 2):
    position_lib.advance(out_of_order, ids, stream[i], furthest)
  assert out_of_order == in_order  # the furthest window of each source decides
  position_lib.advance(out_of_order, ids, stream[0], furthest)  # a straggler changes nothing
  assert out_of_order == in_order and in_order["index"] == 5


def test_generators_and_mixture_draws_are_pure_functions():
  a = randomness.generator(3, randomness.POOL, 0, 1, 2, 3, 4).random(4)
  np.testing.assert_array_equal(
    a, randomness.generator(3, randomness.POOL, 0, 1, 2, 3, 4).random(4)
  )
  assert not np.array_equal(a, randomness.generator(3, randomness.POOL, 1, 1, 2, 3, 4).random(4))
  w = np.array([3.0, 1.0])
  whole = randomness.mixture_sources(0, 0, w, 0, 10_000)
  parts = [
    randomness.mixture_sources(0, 0, w, s, n) for s, n in ((0, 4000), (4000, 97), (4097, 5903))
  ]
  np.testing.assert_array_equal(np.concatenate(parts), whole)  # any start, across blocks
  assert abs((whole == 0).mean() - 0.75) < 0.02


@pytest.mark.parametrize("workers", [1, 4])
def test_parallel_map_keeps_order(workers):
  from controlvla_jax.data import parallel

  out = list(parallel.parallel_map(lambda x: x * x, range(50), workers=workers, depth=7))
  assert out == [(i, i * i) for i in range(50)]
  unordered = list(
    parallel.parallel_map(lambda x: x, range(50), workers=workers, depth=7, ordered=False)
  )
  assert sorted(unordered) == [(i, i) for i in range(50)]
