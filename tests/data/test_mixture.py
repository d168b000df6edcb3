"""Mixtures: training samples datasets by weight; an eval pass reads each dataset once."""

import dataclasses
import itertools

from controlvla_jax import config
from controlvla_jax.data import pipeline, writer


def test_weighted_mixture(fixture_dir, tmp_path, make_cfg, helpers):
  writer.write_dataset(
    iter([helpers.moving_episode()]),
    str(tmp_path),
    "second",
    image_shape=(helpers.H, helpers.W, 3),
    num_objects=helpers.N,
  )
  cfg = make_cfg("droid_7d")
  specs = (
    config.DatasetSpec("fixture", str(fixture_dir), weight=3.0),
    config.DatasetSpec("second", str(tmp_path), weight=1.0),
  )
  cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, datasets=specs))
  windows, summaries = pipeline.window_stream(cfg, train=True)
  sources = [int(w["source"]) for w in itertools.islice(windows, 800)]
  assert abs(sources.count(0) / len(sources) - 0.75) < 0.06  # binomial sd ~0.015
  assert [s.name for s in summaries] == ["fixture", "second"]
  windows, _ = pipeline.window_stream(cfg, train=False)
  sources = [int(w["source"]) for w in windows]
  assert sources == [0] * 12 + [1] * 7
