"""A stream continued from `Batches.position()` gives the batches an uninterrupted stream gives,
bit for bit, without reading what came before: only the current shuffle pool's episodes are
read again, and no frame of a batch before the resume is decoded."""

import itertools

import pytest

from controlvla_jax.data import pipeline, position as position_lib
from controlvla_jax.errors import UserError

N, M = 40, 4  # resume after N batches (more than a pass over the data), then compare M


def _cfg(helpers, droidlike_dir, **data):
  data = {"batch_size": 4, "shuffle_buffer": 12, "repeat_frame_prob": 0.5, "workers": 2, **data}
  return helpers.build_cfg(
    droidlike_dir, "relative_10d", object_branch=True, name="droidlike", **data
  )


def _open(cfg, helpers, pi=0, pc=1, position=None, prefetch=pipeline.PREFETCH):
  return pipeline.make_dataset(
    cfg,
    helpers.wide_stats("relative_10d"),
    helpers.fake_embed(),
    train=True,
    process_index=pi,
    process_count=pc,
    position=position,
    prefetch=prefetch,
  )


def _digest(b) -> bytes:
  parts = (
    b.observation.image,
    b.observation.object_masks,
    b.observation.proprio,
    b.observation.text_embedding,
    b.actions,
    b.action_is_pad,
  )
  return b"".join(x.tobytes() for x in parts)


def _episodes_read(it) -> int:
  return sum(s.episodes_read for s in it.summaries)


@pytest.mark.parametrize("pc", [1, 2])
def test_no_replay_resume_reads_only_the_current_pool(helpers, droidlike_dir, pc):
  cfg = _cfg(helpers, droidlike_dir, batch_size=4 * pc)
  for pi in range(pc):
    # No prefetch thread here, so what is read is exactly what the batches asked for.
    with _open(cfg, helpers, pi, pc, prefetch=0) as it:
      straight = [_digest(b) for b in itertools.islice(it, N + M)]
    with _open(cfg, helpers, pi, pc, prefetch=0) as it:
      first = [_digest(b) for b in itertools.islice(it, N)]
      saved = it.position()
      before = (_episodes_read(it), it.host.windows_to_frames)
    assert first == straight[:N]
    with _open(cfg, helpers, pi, pc, prefetch=0) as it:
      next(it)
      fresh = it.host.windows_to_frames
    with _open(cfg, helpers, pi, pc, position=saved, prefetch=0) as it:
      after = [_digest(next(it))]
      resumed = (_episodes_read(it), it.host.windows_to_frames)
      after += [_digest(b) for b in itertools.islice(it, M - 1)]
    assert after == straight[N:]  # bitwise
    # The resume read the pool it stands in (<= 3 episodes of 8-12 windows: a pool closes at 12
    # windows, a failure has none), the next pool and one episode ahead, and decoded what any
    # first batch decodes: nothing of the N batches before it.
    assert resumed[0] <= 3 + 2 + 1 < before[0]
    assert resumed[1] == fresh < before[1] / 4
    assert saved["sources"]["droidlike[train]"]["epoch"] >= 1  # N batches ran past a pass


def test_every_batch_boundary_resumes_exactly(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir, shuffle_buffer=7, batch_size=3)
  with _open(cfg, helpers) as it:
    straight, positions = [], []
    for b in itertools.islice(it, 12):
      straight.append(_digest(b))
      positions.append(it.position())
  for k in (1, 2, 5, 8, 11):  # inside pools, at pool ends and past the end of a pass
    with _open(cfg, helpers, position=positions[k - 1]) as it:
      assert _digest(next(it)) == straight[k], k


def test_a_position_for_another_process_count_is_refused(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir)
  with _open(cfg, helpers, 0, 2) as it:
    next(it)
    saved = it.position()
  with pytest.raises(UserError, match="positions are for 2 processes, this run has 1") as e:
    _open(cfg, helpers, position=saved)
  assert "resume with 2 processes" in str(e.value)


def test_a_dataset_added_on_resume_starts_at_its_beginning(helpers, droidlike_dir):
  ids = ["droidlike[train]", "fixture[train]"]
  saved = position_lib.start(ids[:1], 0, 1)
  saved["sources"]["droidlike[train]"].update(epoch=3, offset=5)
  saved["index"] = 40
  out = position_lib.resume(saved, ids, 0, 1)
  assert out["index"] == 40 and out["sources"]["droidlike[train]"]["epoch"] == 3
  assert out["sources"]["fixture[train]"] == position_lib.ORIGIN
