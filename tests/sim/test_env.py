"""MetaWorldEnv: layouts, observation schema, ground-truth masks and the absolute-target action."""

from __future__ import annotations

import numpy as np
import pytest

from controlvla_jax.sim import camera as camera_lib, expert

S = 48  # the conftest env's image size


def project(env, camera: str, point: np.ndarray) -> np.ndarray:
  """Pixel (row, col) of a world point in the upright image, from MuJoCo's pinhole camera."""
  cam = env.model.camera(camera).id
  p = env.data.cam_xmat[cam].reshape(3, 3).T @ (point - env.data.cam_xpos[cam])
  f = 0.5 * S / np.tan(np.deg2rad(env.model.cam_fovy[cam]) / 2)  # camera looks along -z, y up
  row, col = S / 2 - f * p[1] / -p[2], S / 2 + f * p[0] / -p[2]
  if camera in camera_lib.UPSIDE_DOWN:
    row, col = S - row, S - col
  return np.array([row, col])


def touches_border(mask: np.ndarray) -> bool:
  return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def centroid(mask: np.ndarray) -> np.ndarray:
  rows, cols = np.nonzero(mask)
  return np.array([rows.mean() + 0.5, cols.mean() + 0.5])  # pixel centres, as `project` measures


def object_points(env) -> list[np.ndarray]:
  """World centres of pick-place's two objects: the puck geom and the goal site."""
  return [env.data.geom_xpos[env.masks.ids.geom_object == 0].mean(0), env.data.site("goal").xpos]


def test_observation_schema(env):
  obs = env.reset(0)
  assert obs["wrist_image_left"].shape == obs["exterior_image_1_left"].shape == (S, S, 3)
  assert obs["wrist_image_left"].dtype == np.uint8
  assert obs["object_masks"].shape == (2, S, S) and obs["object_masks"].dtype == np.uint8
  assert set(np.unique(obs["object_masks"])) <= {0, 1}
  for key, size in (("cartesian_position", 6), ("gripper_position", 1), ("joint_position", 7)):
    assert obs[key].shape == (size,) and obs[key].dtype == np.float64, key
  np.testing.assert_allclose(obs["cartesian_position"][:3], env.data.body("hand").xpos)
  assert env.mask_image_key == "wrist_image_left" and env.exterior_camera == "corner3"


def test_reset_seed_fixes_the_layout(env):
  def layout():
    return np.concatenate([env.data.body("obj").xpos, env.data.site("goal").xpos])

  env.reset(5)
  first = layout()
  env.reset(6)
  other = layout()
  env.step(np.array([1.0, 0, 0, 0]))
  env.reset(5)
  np.testing.assert_array_equal(layout(), first)
  assert np.abs(other - first).max() > 1e-3
  # The state vector's first object sits where the body is; it is a copy.
  state = env.state
  np.testing.assert_allclose(state[4:7], env.data.body("obj").xpos, atol=1e-6)
  state[:] = 0
  assert np.abs(env.state[:3]).max() > 0


@pytest.mark.parametrize("camera", ["gripperPOV", "corner3"])
def test_masks_sit_where_the_objects_project(env, camera):
  """Upright, unmirrored, and object i is always the same object while things move."""
  from controlvla_jax.sim import masks as sim_masks

  provider = sim_masks.SimMaskProvider(env.model, env.data, env.cameras, camera)
  provider.start(None, env.object_names)
  env.reset(3)
  checked = 0
  for t in range(60):
    masks = provider.track()
    for i, point in enumerate(object_points(env)):
      if masks[i].any() and not touches_border(masks[i]):  # whole, so its centroid is its centre
        error = np.linalg.norm(centroid(masks[i]) - project(env, camera, point))
        assert error < 1.5 + 0.3 * np.sqrt(masks[i].sum()), (camera, t, i, error)
        checked += 1
    env.step(env.expert_action())
  assert checked >= 30


def hidden_puck_iou(env, camera: str) -> float:
  """IoU of the puck's mask with the pixels that change when its geoms are not drawn."""
  obs = env.reset(0)
  geoms = np.flatnonzero(env.masks.ids.geom_object == 0)
  groups = env.model.geom_group[geoms].copy()
  env.model.geom_group[geoms] = 5  # MuJoCo's default scene option shows groups 0-2 only
  try:
    hidden = env.cameras.rgb(env.data, camera)
  finally:
    env.model.geom_group[geoms] = groups
  changed = np.any(hidden != obs[env.mask_image_key], axis=-1)
  mask = obs["object_masks"][0].astype(bool)
  assert mask.sum() >= 5
  return (changed & mask).sum() / (changed | mask).sum()


def test_masks_are_the_pixels_the_object_covers(env):
  assert hidden_puck_iou(env, "gripperPOV") > 0.9


def test_a_third_person_policy_camera_gets_the_masks():
  from controlvla_jax.sim import env as env_lib

  with env_lib.MetaWorldEnv("pick-place-v3", camera="corner3", image_size=96) as corner:
    assert corner.mask_image_key == "exterior_image_1_left"
    assert corner.exterior_camera == "corner3"
    assert hidden_puck_iou(corner, "corner3") > 0.9
  with pytest.raises(ValueError, match="gripperPOV"):
    env_lib.MetaWorldEnv("pick-place-v3", camera="corner7")


def test_mask_of_an_object_out_of_view_is_empty(env):
  env.reset(0)
  joint = env.model.joint(env.model.body("obj").jntadr[0])
  env.data.qpos[joint.qposadr[0] : joint.qposadr[0] + 3] = [0.0, 5.0, -3.0]  # far below the floor
  import mujoco

  mujoco.mj_forward(env.model, env.data)
  masks = env.observe()["object_masks"]
  assert masks[0].sum() == 0 and masks[0].dtype == np.uint8
  env.reset(0)


def test_target_round_trip(env):
  env.reset(1)
  rng = np.random.default_rng(0)
  for _ in range(5):
    action = np.append(rng.uniform(-1, 1, 3), rng.uniform(0, 1))
    target = env.target_from_delta(action)
    assert target.shape == (7,)
    np.testing.assert_allclose(env.delta_from_target(target), action, atol=1e-12)


def test_step_target_moves_the_hand_to_the_target(env):
  env.reset(2)
  start = env.data.body("hand").xpos.copy()
  target = np.concatenate([start + [0.06, -0.04, 0.05], [np.pi, 0, 0], [0.0]])
  distances = []
  for _ in range(20):
    result = env.step_target(target)
    distances.append(np.linalg.norm(result.obs["cartesian_position"][:3] - target[:3]))
  assert distances[0] < np.linalg.norm(start - target[:3])
  assert distances[-1] < 0.01 and np.all(np.diff(distances[:8]) < 0)


def test_gripper_position_is_droid_closedness(env):
  obs = env.reset(0)
  assert obs["gripper_position"][0] < 0.05  # open at reset
  for _ in range(15):
    result = env.step(np.array([0, 0, 0, 1.0]))
  assert result.obs["gripper_position"][0] > 0.95
  for _ in range(15):
    result = env.step(np.array([0, 0, 0, -1.0]))
  assert result.obs["gripper_position"][0] < 0.05


def test_recorded_targets_replay_the_demo(env):
  """Absolute targets stepped through step_target reproduce the expert's episode frame for frame."""
  demo = expert.run_expert(env, seed=4, extra_steps=2)
  assert demo.success
  obs = env.reset(4)
  for t in range(demo.length):
    np.testing.assert_array_equal(obs["object_masks"], demo.observation["object_masks"][t])
    np.testing.assert_array_equal(obs["wrist_image_left"], demo.observation["wrist_image_left"][t])
    result = env.step_target(demo.action[t])
    obs = result.obs
  assert result.success


def test_environments_built_by_threads_at_once_all_start():
  """Meta-World's MT1 draws its 50 goals from NumPy's process-wide random state and checks they
  differ: the parallel evaluation's workers build their environments at the same moment, and
  without one construction at a time their draws interleaved and the check failed."""
  import threading

  from controlvla_jax.sim import env as env_lib

  env_lib._benchmark.cache_clear()
  tasks = ["button-press-topdown-v3", "door-open-v3", "drawer-close-v3", "reach-v3"] * 2
  barrier, errors = threading.Barrier(len(tasks)), []

  def build(task):
    barrier.wait()
    try:
      env_lib._make_env(task)
    except Exception as e:  # noqa: BLE001 - every worker's failure is reported below
      errors.append(f"{task}: {e!r}")

  threads = [threading.Thread(target=build, args=(t,)) for t in tasks]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert not errors, errors
  # Each task's benchmark is built once and the same goals are handed to every environment.
  assert env_lib._benchmark("door-open-v3") is env_lib._benchmark("door-open-v3")
