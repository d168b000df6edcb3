"""Appearance perturbations (sim/perturb.py) through MetaWorldEnv: the images change where the
objects or the table are and nowhere else, while masks, segmentation and physics stay the same."""

from __future__ import annotations

import numpy as np
import pytest

from controlvla_jax.sim import perturb

S = 48
SEED = 3  # the layout compared across perturbations
TASKS = ("bin-picking-v3", "door-unlock-v3")
VARIANTS = (None, *perturb.PERTURBATIONS)
VIEWS = (("wrist_image_left", "gripperPOV"), ("exterior_image_1_left", "corner3"))
# Fixed Meta-World actions: move, close the gripper, move again.
ACTIONS = np.array([[0.5, 0.3, -0.8, -1.0]] * 6 + [[-0.4, 0.6, 0.5, 1.0]] * 6)


def run(task: str, perturbation: str | None) -> dict:
  """Observations, segmentations and poses of one layout, after a reset to another one first."""
  from controlvla_jax.sim import env as env_lib

  with env_lib.MetaWorldEnv(task, image_size=S, seed=0, perturbation=perturbation) as env:
    env.reset(SEED + 1)  # the change must survive resets: Meta-World keeps the model
    env.step(ACTIONS[0])
    obs = env.reset(SEED)
    out = {
      "obs": obs,
      "seg": {cam: env.cameras.segmentation(env.data, cam) for _, cam in VIEWS},
      "ids": env.masks.ids,
      "table": perturb.table_geoms(env.model),
      "matid": env.model.geom_matid.copy(),
      "poses": [],
    }
    for action in ACTIONS:
      step = env.step(action)
      out["poses"].append(
        np.concatenate([step.obs["cartesian_position"], step.obs["joint_position"]])
      )
    return out


@pytest.fixture(scope="module")
def runs():
  return {(task, p): run(task, p) for task in TASKS for p in VARIANTS}


def object_label(result: dict, camera: str) -> np.ndarray:
  """int [S, S]: the task object seen at each pixel, -1 for none (as sim/masks.py labels)."""
  from controlvla_jax.sim import masks as sim_masks

  masks = sim_masks.masks_from_segmentation(result["seg"][camera], result["ids"])
  return np.where(masks.any(0), masks.argmax(0), -1)


def geom_pixels(result: dict, camera: str, geoms: np.ndarray) -> np.ndarray:
  """bool [S, S]: pixels whose nearest surface is one of `geoms`."""
  seg = result["seg"][camera]
  return (seg[..., 1] == 5) & np.isin(seg[..., 0], geoms)  # 5: mjOBJ_GEOM


def mean_shift(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
  """Distance (0-255 units) between the mean colours of two images over pixels `where`."""
  return float(np.linalg.norm(a[where].mean(0) - b[where].mean(0)))


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("perturbation", perturb.PERTURBATIONS)
def test_masks_segmentation_and_physics_are_unchanged(runs, task, perturbation):
  base, other = runs[task, None], runs[task, perturbation]
  np.testing.assert_array_equal(other["obs"]["object_masks"], base["obs"]["object_masks"])
  assert base["obs"]["object_masks"].any()
  for _, cam in VIEWS:
    np.testing.assert_array_equal(other["seg"][cam], base["seg"][cam])
  np.testing.assert_array_equal(
    other["obs"]["cartesian_position"], base["obs"]["cartesian_position"]
  )
  np.testing.assert_array_equal(np.stack(other["poses"]), np.stack(base["poses"]))
  assert np.abs(base["poses"][-1] - base["poses"][0]).max() > 1e-2  # the actions moved the arm


@pytest.mark.parametrize("task", TASKS)
def test_object_color_changes_the_objects_and_nothing_else(runs, task):
  base, other = runs[task, None], runs[task, "object_color"]
  checked = 0
  for key, cam in VIEWS:
    label = object_label(base, cam)
    for i in range(len(base["ids"].names)):
      where = label == i
      if where.sum() >= 2:
        shift = mean_shift(other["obs"][key], base["obs"][key], where)
        assert shift > 60, (key, base["ids"].names[i], shift)
        checked += 1
    outside = label < 0
    same = (other["obs"][key] == base["obs"][key]).all(-1)
    assert same[outside].mean() > 0.99, (key, same[outside].mean())
  assert checked >= 3
  owned = base["ids"].geom_object >= 0
  assert (other["matid"][owned] == -1).all() and (base["matid"][owned] >= 0).any()


@pytest.mark.parametrize("task", TASKS)
def test_table_color_changes_the_table_and_not_the_objects(runs, task):
  base, other = runs[task, None], runs[task, "table_color"]
  for key, cam in VIEWS:
    table = geom_pixels(base, cam, base["table"])
    assert table.mean() > 0.1, (key, table.mean())  # the table fills part of every view
    assert mean_shift(other["obs"][key], base["obs"][key], table) > 60, key
    objects = object_label(base, cam) >= 0
    same = (other["obs"][key] == base["obs"][key]).all(-1)
    assert same[objects].mean() > 0.99, key
  assert (other["matid"][base["table"]] == -1).all()


def test_in_domain_is_the_unperturbed_model(runs):
  base = runs["bin-picking-v3", None]
  assert (base["matid"][base["table"]] >= 0).any()
  assert (base["matid"][base["ids"].geom_object >= 0] >= 0).any()


def test_shifted_colours_are_far_from_the_originals():
  grid = np.linspace(0.0, 1.0, 6)
  for rgb in np.stack(np.meshgrid(grid, grid, grid), -1).reshape(-1, 3):
    for index in range(3):
      new = perturb.shifted_rgb(rgb, index)
      assert np.linalg.norm(new - rgb) >= perturb.MIN_DISTANCE, (rgb, index, new)
      assert ((new >= 0) & (new <= 1)).all()
  np.testing.assert_array_equal(perturb.shifted_rgb([0.8, 0, 0], 0), [0, 0.8, 0.8])


def test_unknown_perturbation_names_the_valid_ones(runs):
  from controlvla_jax.sim import env as env_lib

  with pytest.raises(ValueError, match="object_color, table_color"):
    perturb.check("object_colour")
  with pytest.raises(ValueError, match="choose from object_color, table_color"):
    perturb.apply(runs["bin-picking-v3", None]["matid"], "bin-picking-v3", "hue")
  with pytest.raises(ValueError, match="Unknown perturbation 'sepia'"):
    env_lib.MetaWorldEnv("bin-picking-v3", image_size=S, perturbation="sepia")
  perturb.check(None)
