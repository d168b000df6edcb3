"""The task registry against Meta-World itself: split names, and every object in its model."""

from __future__ import annotations

import metaworld
import numpy as np
import pytest

from controlvla_jax.sim import masks as sim_masks, tasks


def test_registry_covers_metaworld_and_its_ml45_split():
  assert set(tasks.TASKS) == set(metaworld.env_dict.ALL_V3_ENVIRONMENTS)
  assert set(tasks.ML45_TRAIN) == set(metaworld.env_dict.ML45_V3["train"])
  assert set(tasks.ML45_TEST) == set(metaworld.env_dict.ML45_V3["test"])
  instructions = [spec.instruction for spec in tasks.TASKS.values()]
  assert all(instructions) and len(set(instructions)) == len(instructions)


def test_parse_expands_groups_and_catches_typos():
  assert tasks.parse("ml45-test") == tasks.ML45_TEST
  parsed = tasks.parse("pick-place-v3, door-open-v3,pick-place-v3")
  assert parsed == ("pick-place-v3", "door-open-v3")
  with pytest.raises(ValueError, match="pick-place-v3"):
    tasks.parse("pick-plce-v3")


@pytest.mark.parametrize("name", sorted(tasks.TASKS))
def test_every_object_is_a_visible_body_or_site_of_its_model(name):
  model = metaworld.env_dict.ALL_V3_ENVIRONMENTS[name]().model
  spec = tasks.get(name)
  ids = sim_masks.object_ids(model, spec.objects)  # raises, listing bodies and sites, if one is not
  shown = model.geom_group < 3  # geom groups MuJoCo's default scene option renders
  for k, obj in enumerate(spec.objects):
    geoms = int(np.sum((ids.geom_object == k) & shown))
    sites = int(np.sum(ids.site_object == k))
    assert geoms + sites > 0, (
      f"{name}: {obj!r} owns nothing that renders; bodies {sim_masks.body_names(model)}"
    )
