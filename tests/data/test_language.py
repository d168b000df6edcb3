"""One embedding per distinct instruction; a random one of an episode's instructions in training."""

import numpy as np
import pytest

from controlvla_jax.data import language, pipeline


def test_each_distinct_instruction_is_embedded_once(helpers):
  calls = []
  texts = language.TextEmbeddings(helpers.fake_embed(calls), 8)
  a = texts(["pick", "place", "pick"])
  b = texts(["place", "open", "pick"])
  assert calls == [["pick", "place"], ["open"]]
  np.testing.assert_array_equal(a[0], b[2])
  np.testing.assert_array_equal(a[1], b[0])
  assert len(texts) == 3
  with pytest.raises(ValueError, match="model.text_dim"):
    language.TextEmbeddings(helpers.fake_embed(), 5)(["x"])


def test_training_draws_among_an_episodes_instructions(make_cfg, helpers):
  calls = []
  cfg = make_cfg("droid_7d", batch_size=12, shuffle_buffer=4)
  with pipeline.make_dataset(
    cfg,
    helpers.wide_stats("droid_7d"),
    helpers.fake_embed(calls),
    train=True,
    process_index=0,
    process_count=1,
  ) as it:
    seen = {tuple(e) for _ in range(12) for e in next(it).observation.text_embedding}
  embedded = [t for c in calls for t in c]
  assert len(embedded) == len(set(embedded))  # never twice
  # moving: "pick up the cup" / "grab the cup" (its third is empty); static: only "open the drawer"
  assert set(embedded) == {"pick up the cup", "grab the cup", "open the drawer"}
  assert len(seen) == 3
