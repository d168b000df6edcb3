"""The shape annotations of Observation and Batch, checked at run time (jaxtyping + beartype)."""

import dataclasses

import numpy as np
import pytest
from jaxtyping import TypeCheckError

from controlvla_jax import types
from controlvla_jax.models import config as mc


def test_fake_batches_of_every_variant_fit_the_annotations():
  for cfg in (mc.tiny(), mc.tiny().with_object_branch(), mc.sim().with_object_branch()):
    types.check(cfg.fake_batch(3))
    types.check(cfg.fake_obs(2))


@pytest.mark.parametrize(
  "field, bad",
  [
    ("image", lambda o: o.image[:, :1]),  # T_o of the image differs from the proprio's
    ("image", lambda o: o.image.astype(np.float32)),  # pixels are uint8
    ("text_embedding", lambda o: o.text_embedding[:1]),  # another batch size
    ("object_masks", lambda o: o.object_masks[..., :5]),  # masks of another width
  ],
)
def test_mismatched_fields_are_refused(field, bad):
  obs = mc.tiny().with_object_branch().fake_obs(2)
  with pytest.raises(TypeCheckError):
    types.check(dataclasses.replace(obs, **{field: bad(obs)}))


def test_a_batch_whose_actions_disagree_is_refused():
  batch = mc.tiny().fake_batch(2)
  with pytest.raises(TypeCheckError):
    types.check(dataclasses.replace(batch, action_is_pad=batch.action_is_pad[:, :3]))
