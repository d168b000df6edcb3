"""The in-memory few-shot source: the pipeline's windows, normalization and frames, batches that
are a pure function of the step, and the trainer's data.in_memory switch."""

import dataclasses

import cv2
import jax
import numpy as np
import pytest

from controlvla_jax.data import frames, memory, normalize, packing
from controlvla_jax.training import sharding

PROPRIO_KEYS = (3, 6, 6, 1)  # data.proprio="relative"


def _stats() -> normalize.NormStats:
  stats = lambda d, lo: normalize.Stats(
    np.zeros(d),
    np.ones(d),
    np.full(d, -lo),
    np.full(d, lo),
    min=np.full(d, -lo),
    max=np.full(d, lo),
  )
  return normalize.NormStats(stats(10, 2.0), stats(16, 1.0), "relative_10d", scheme="minmax")


def _cfg(helpers, droidlike_dir, **data):
  """The released data recipe: commanded targets, stride 2, relative proprio, idle trimming."""
  base = dict(
    name="droidlike",
    action_space="relative_10d",
    object_branch=True,
    action_target="commanded",
    proprio="relative",
    frame_stride=2,
    filter_idle=True,
    in_memory=True,
  )
  cfg = helpers.build_cfg(droidlike_dir, **{**base, **data})
  return dataclasses.replace(
    cfg, model=cfg.model.replace(proprio_dim=16, proprio_keys=PROPRIO_KEYS)
  )


def test_windows_are_the_pipelines(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir)
  stats = _stats()
  store = memory.load(cfg, stats, helpers.fake_embed())
  reference = helpers.windows_by_key(cfg)
  mine = {
    (store.file_paths[e], int(s)): i
    for i, (e, s) in enumerate(zip(store.episode, store.step, strict=True))
  }
  assert set(mine) == set(reference) and len(mine) == store.num_windows
  assert store.counts["skipped_not_success"] == 1 and store.counts["idle_steps"] > 0
  for key, w in reference.items():
    i = mine[key]
    np.testing.assert_allclose(store.actions[i], stats.normalize_actions(w["actions"]), atol=1e-6)
    np.testing.assert_allclose(store.proprio[i], stats.normalize_proprio(w["proprio"]), atol=1e-6)
    np.testing.assert_array_equal(store.action_is_pad[i], w["action_is_pad"])
    for t, jpeg in enumerate(w["image"]):  # the same frames, decoded and resized once
      want = cv2.resize(
        frames.decode(jpeg, helpers.SIZE), (helpers.SIZE,) * 2, interpolation=cv2.INTER_AREA
      )
      np.testing.assert_array_equal(store.frames[store.frame_ids[i, t]], want)
      np.testing.assert_array_equal(
        packing.unpack_masks(store.mask_bits[store.frame_ids[i, t]], store.mask_width),
        packing.unpack_masks(w["masks"][t], w["mask_width"]),
      )


def test_repeat_frame_windows_and_instructions(helpers, droidlike_dir):
  from controlvla_jax.serving.policy import hash_embedder

  cfg = _cfg(helpers, droidlike_dir, repeat_frame_prob=1.0)
  store = memory.load(cfg, _stats(), hash_embedder(cfg.model.text_dim))  # distinct vectors
  # the repeated variant: every history frame is the current one, proprio as the pipeline's
  np.testing.assert_array_equal(store.repeat_ids, np.repeat(store.repeat_ids[:, -1:], 2, 1))
  np.testing.assert_array_equal(store.repeat_ids[:, -1], store.frame_ids[:, -1])
  assert 0 < store.repeatable.sum() < store.num_windows
  feeder = memory.Feeder(cfg, store, sharding.make_mesh(1))
  rows = [feeder.rows(s) for s in range(200)]
  drawn = {}  # episode -> the instructions its windows were given
  for r in rows:  # p = 1: every window before its first grasp repeats, none after it
    np.testing.assert_array_equal(r["repeat"], store.repeatable[r["window"]])
    for w, emb in zip(r["window"], r["text_embedding"], strict=True):
      (text,) = np.flatnonzero((store.texts == emb).all(1))
      drawn.setdefault(int(store.episode[w]), set()).add(int(text))
  for e, texts in drawn.items():  # every non-empty phrasing of an episode, and nothing else
    assert texts == set(store.text_options[e, : store.text_count[e]].tolist())
  assert {int(c) for c in store.text_count} == {2, 3}  # the first is empty in every third episode


def test_epochs_visit_every_window_once(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir, batch_size=4)
  store = memory.load(cfg, _stats(), helpers.fake_embed())
  feeder = memory.Feeder(cfg, store, sharding.make_mesh(1))
  w = store.num_windows
  seen = np.concatenate([feeder.rows(s)["window"] for s in range(-(-2 * w // 4))])[: 2 * w]
  assert sorted(seen[:w]) == list(range(w)) and sorted(seen[w:]) == list(range(w))
  assert list(seen[:w]) != list(seen[w:])  # each epoch its own order


def test_batches_are_a_function_of_the_step(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir, repeat_frame_prob=0.5)
  store = memory.load(cfg, _stats(), helpers.fake_embed())
  feeder = memory.Feeder(cfg, store, sharding.make_mesh(1))
  a = [jax.device_get(b) for b, _ in zip(feeder.batches(0), range(4), strict=False)]
  b = jax.device_get(next(memory.Feeder(cfg, store, sharding.make_mesh(1)).batches(3)))
  for x, y in zip(jax.tree.leaves(a[3]), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(x, y)
  assert a[0].observation.image.shape == (4, 2, helpers.SIZE, helpers.SIZE, 3)
  assert a[0].observation.object_masks.shape == (4, 2, helpers.N, helpers.SIZE, helpers.SIZE)
  assert not np.array_equal(a[0].observation.image, a[1].observation.image)


def test_eval_batches_match_the_pipelines_frames(helpers, droidlike_dir):
  """Without augmentation the device transform is the pipeline's centre crop, masks alike."""
  cfg = _cfg(helpers, droidlike_dir, augment=False)
  store = memory.load(cfg, _stats(), helpers.fake_embed())
  feeder = memory.Feeder(cfg, store, sharding.make_mesh(1))
  rows, batch = feeder.rows(0), jax.device_get(feeder(0))
  reference = helpers.windows_by_key(cfg)
  for b, i in enumerate(rows["window"]):
    w = reference[(store.file_paths[store.episode[i]], int(store.step[i]))]
    image, masks = frames.eval_transform(
      [frames.decode(j, helpers.SIZE) for j in w["image"]],
      packing.unpack_masks(w["masks"], w["mask_width"]),
      helpers.SIZE,
      cfg.data.crop_scale,
    )
    assert np.abs(batch.observation.image[b].astype(int) - image).max() <= 1
    np.testing.assert_array_equal(batch.observation.object_masks[b], masks)


def test_frames_on_the_host_give_the_same_batches(helpers, droidlike_dir):
  cfg = _cfg(helpers, droidlike_dir)
  store = memory.load(cfg, _stats(), helpers.fake_embed())
  on_device = memory.Feeder(cfg, store, sharding.make_mesh(1))
  host_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, in_memory_device_bytes=0))
  on_host = memory.Feeder(host_cfg, store, sharding.make_mesh(1))
  assert on_device.on_device and not on_host.on_device
  for x, y in zip(
    jax.tree.leaves(jax.device_get(on_device(2))),
    jax.tree.leaves(jax.device_get(on_host(2))),
    strict=True,
  ):
    np.testing.assert_array_equal(x, y)


def test_unequal_mixture_weights_are_refused(helpers, droidlike_dir):
  from controlvla_jax import config
  from controlvla_jax.errors import UserError

  cfg = _cfg(helpers, droidlike_dir)
  specs = (
    config.DatasetSpec("droidlike", str(droidlike_dir), weight=1.0),
    config.DatasetSpec("droidlike", str(droidlike_dir), weight=2.0),
  )
  cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, datasets=specs))
  with pytest.raises(UserError, match="equal"):
    memory.load(cfg, _stats(), helpers.fake_embed())


def test_trainer_trains_from_memory(helpers, droidlike_dir, tmp_path):
  """The trainer's data-source switch: a few steps of the tiny policy from the in-memory set."""
  from controlvla_jax import config
  from controlvla_jax.training import trainer

  cfg = _cfg(helpers, droidlike_dir)
  m = cfg.model  # one layer of each: the switch is the same at any depth, at half the compile
  one_layer = m.replace(
    vision=dataclasses.replace(m.vision, depth=1), denoiser=dataclasses.replace(m.denoiser, depth=1)
  )
  cfg = dataclasses.replace(
    cfg,
    model=one_layer,
    train=config.TrainConfig(
      steps=3, log_every=1, checkpoint_every=3, workdir=str(tmp_path / "run")
    ),
    optim=config.OptimizerConfig(warmup_steps=1),
  )
  batch_fn = trainer.pipeline_batches(cfg, _stats(), helpers.fake_embed())
  state = trainer.train(cfg, "pretrain", batches=batch_fn, stats=_stats(), progress=False)
  assert int(state.step) == 3
