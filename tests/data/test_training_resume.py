"""Pre-training on a DROID-schema dataset through the real pipeline (worker threads decoding
frames, shuffle pools, augmentation, repeat-frame draws): two fresh runs log the same losses, and
a run stopped after step 40's checkpoint and resumed to 60 logs the uninterrupted run's losses
for steps 41-60, its data stream continued from the checkpoint, not replayed."""

import dataclasses
import json

import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.data import pipeline, stats as stats_lib
from controlvla_jax.serving.policy import hash_embedder
from controlvla_jax.training import checkpoints, trainer

STEPS, STOP = 60, 40


class Interrupt(Exception):
  pass


class StopAfter:
  """The trainer's batch iterator, preempted when asked for batch `stop` + 1 (after the
  checkpoint at `stop` is written); position() and restore() pass through."""

  def __init__(self, inner, stop: int | None):
    self.inner, self.stop, self.served = inner, stop, 0

  def position(self):
    return self.inner.position()

  def restore(self, position):
    self.inner.restore(position)

  def __iter__(self):
    return self

  def __next__(self):
    if self.served == self.stop:
      self.inner.close()
      raise Interrupt
    self.served += 1
    return next(self.inner)


def _cfg(workdir, droidlike_dir):
  cfg = config_lib.get(
    "tiny",
    [
      f"train.workdir={workdir}",
      f"train.steps={STEPS}",
      "train.log_every=1",
      "train.checkpoint_every=20",
      "optim.warmup_steps=5",
      "model.vision.depth=1",
      "model.denoiser.depth=1",
      "data.batch_size=4",
      "data.shuffle_buffer=16",
      "data.workers=2",
      "data.repeat_frame_prob=0.5",
      "data.filter_idle=True",
    ],
  )
  spec = config_lib.DatasetSpec("droidlike", str(droidlike_dir))
  return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, datasets=(spec,)))


def _run(cfg, stats, stop=None, opened=None):
  inner = trainer.pipeline_batches(cfg, stats, hash_embedder(cfg.model.text_dim))

  def batches(start):
    it = StopAfter(inner(start), stop)
    if opened is not None:
      opened.append(it.inner)
    return it

  return trainer.train(cfg, "pretrain", batches=batches, stats=stats, progress=False)


def _losses(workdir) -> dict[int, float]:
  rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  return {r["step"]: r["loss"] for r in rows}


@pytest.fixture(scope="module")
def straight(tmp_path_factory, droidlike_dir):
  workdir = tmp_path_factory.mktemp("straight")
  cfg = _cfg(workdir, droidlike_dir)
  stats = stats_lib.compute_stats(cfg, progress=False)
  _run(cfg, stats)
  return stats, _losses(workdir)


@pytest.mark.slow
def test_fresh_runs_agree_and_a_resume_continues_the_stream(straight, droidlike_dir, tmp_path):
  stats, want = straight
  assert sorted(want) == list(range(1, STEPS + 1))
  cfg = _cfg(tmp_path, droidlike_dir)
  with pytest.raises(Interrupt):
    _run(cfg, stats, stop=STOP)
  assert _losses(tmp_path) == {s: want[s] for s in range(1, STOP + 1)}  # two fresh runs
  opened = []
  _run(cfg, stats, opened=opened)
  assert _losses(tmp_path) == want  # steps 41-60 after the resume, bit for bit
  # The resumed stream took at most its 20 batches, what its prefetch holds and the windows in
  # flight: never the 40 batches before the checkpoint.
  (resumed,) = opened
  ahead = (pipeline.PREFETCH + 1) * 4 + max(2 * 4, 4 * 2)
  assert resumed.host.windows_to_frames <= (STEPS - STOP) * 4 + ahead < STOP * 4
  mngr = checkpoints.manager(tmp_path)
  try:
    data = checkpoints.restore_data(mngr, STEPS)
  finally:
    mngr.close()
  assert data["stats_hash"] == stats_lib.fingerprint(stats)
  (host,) = data["pipeline"]["hosts"]
  assert data["pipeline"]["process_count"] == 1 and host["index"] >= STEPS * 4
