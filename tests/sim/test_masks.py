"""Ground-truth masks: which geoms and sites belong to which object, and segmentation to masks."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from controlvla_jax.sim import masks as sim_masks

MODEL = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="box">
      <geom name="box_geom" type="box" size="0.1 0.1 0.1"/>
      <body name="lid">
        <geom name="lid_geom" type="box" size="0.1 0.1 0.01"/>
        <body name="knob"><geom name="knob_geom" type="sphere" size="0.02"/></body>
      </body>
      <body name="latch"><geom name="latch_geom" type="sphere" size="0.01"/></body>
    </body>
    <site name="goal" size="0.02"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def model():
  return mujoco.MjModel.from_xml_string(MODEL)


def geom(model, name):
  return model.geom(name).id


def test_named_bodies_own_their_subtree_minus_named_descendants(model):
  ids = sim_masks.object_ids(model, ["lid", "box", "goal"])
  owner = {model.geom(i).name: int(ids.geom_object[i]) for i in range(model.ngeom)}
  assert owner == {"floor": -1, "box_geom": 1, "lid_geom": 0, "knob_geom": 0, "latch_geom": 1}
  assert ids.site_object[model.site("goal").id] == 2


def test_unknown_object_names_list_what_exists(model):
  with pytest.raises(ValueError, match="knob"):
    sim_masks.object_ids(model, ["handle"])


def test_masks_from_segmentation(model):
  ids = sim_masks.object_ids(model, ["lid", "goal"])
  seg = np.full((3, 4, 2), -1, np.int32)  # background
  seg[0, 0] = (geom(model, "knob_geom"), mujoco.mjtObj.mjOBJ_GEOM)
  seg[1, 2] = (geom(model, "box_geom"), mujoco.mjtObj.mjOBJ_GEOM)  # not an object
  seg[2, 3] = (model.site("goal").id, mujoco.mjtObj.mjOBJ_SITE)
  # the floor is geom 0 and the goal site 0: the type, not the id, tells them apart
  assert geom(model, "floor") == model.site("goal").id == 0
  seg[2, 0] = (0, mujoco.mjtObj.mjOBJ_GEOM)
  out = sim_masks.masks_from_segmentation(seg, ids)
  expected = np.zeros((2, 3, 4), np.uint8)
  expected[0, 0, 0] = 1
  expected[1, 2, 3] = 1
  np.testing.assert_array_equal(out, expected)
  assert out.dtype == np.uint8
