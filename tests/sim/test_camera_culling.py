"""Exact frustum culling (sim/culling.py): the culled render is the whole scene's, bit for bit.

Culling is on by default in `Cameras`; `cull=False` renders every geom of the scene and is the
reference here.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from controlvla_jax.sim import culling, env as env_lib, scene_geoms

CAMERAS = ("gripperPOV", "corner", "corner2", "corner3")  # every camera the project renders
TASKS = ("bin-picking-v3", "hand-insert-v3", "box-close-v3", "door-open-v3")


@pytest.fixture(scope="module")
def envs():
  """task -> one 64-px environment of it, built on first use and shared by this file's tests
  (building one costs about 3 CPU s, most of a test here)."""
  built = {}

  def get(task):
    if task not in built:
      built[task] = env_lib.MetaWorldEnv(task, image_size=64, seed=0, render=())
    return built[task]

  yield get
  for env in built.values():
    env.close()


def _random_arm_pose(env, rng):
  model, data = env.model, env.data
  for name in env_lib.ARM_JOINTS:
    joint = model.joint(name)
    low, high = joint.range if joint.limited else (-np.pi, np.pi)
    data.qpos[joint.qposadr[0]] = rng.uniform(low, high)
  mujoco.mj_forward(model, data)


def _compare_every_view(env, phase):
  """Asserts culled == whole for every camera and mode; returns the wrist views' drop counts."""
  cams, wrist = env.cameras, []
  for camera in CAMERAS:
    for mode in ("rgb", "segmentation"):
      render = getattr(cams, mode)
      cams.cull = True
      culled = render(env.data, camera)
      dropped = cams.dropped
      cams.cull = False
      whole = render(env.data, camera)
      assert cams.dropped == 0
      np.testing.assert_array_equal(culled, whole, err_msg=f"{phase}, {camera}, {mode}")
      if camera == "gripperPOV":
        wrist.append(dropped)
  cams.cull = True
  return wrist


@pytest.mark.parametrize("task", TASKS)
def test_culled_renders_are_bitwise_the_whole_scenes(envs, task):
  """Along the scripted expert's episode (steps 0, 20 and 40) and at two random
  arm poses, RGB frames and segmentations from every camera are bitwise the same with culling
  as without, and at every expert state culling drops geoms from the wrist camera's scene in
  both modes (the arm's links behind it), so the equality is not that of culling switched off."""
  rng = np.random.default_rng(0)
  env = envs(task)
  env.reset(0)
  for step in range(41):
    if step % 20 == 0:
      wrist = _compare_every_view(env, f"expert step {step}")
      assert min(wrist) > 0, f"nothing culled for the wrist camera at step {step}"
    env.step(env.expert_action())
  for pose in range(2):
    _random_arm_pose(env, rng)
    _compare_every_view(env, f"random arm pose {pose}")


_XML = """
<mujoco>
  <asset><mesh name="tetra" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 .1" rgba=".5 .5 .5 1"/>
    <body name="b" pos="0 0 .5"><freejoint/>
      <geom name="ball" type="sphere" size=".1" rgba="1 0 0 .5"/>
      <geom name="block" type="box" size=".1 .2 .3" pos=".3 0 0" euler="10 20 30"/>
      <geom name="pill" type="capsule" size=".05 .2" pos="0 .3 0"/>
      <geom name="tetra" type="mesh" mesh="tetra" pos="0 0 .3"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_a_moved_scene_entry_carries_every_field():
  """The NumPy view of a scene's geoms reads what the bindings read, field by field, and moving
  an entry as raw bytes carries every field the bindings expose (labels on, so that one too)."""
  model = mujoco.MjModel.from_xml_string(_XML)
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  scene, option = mujoco.MjvScene(model, 50), mujoco.MjvOption()
  option.label = mujoco.mjtLabel.mjLABEL_GEOM
  camera = mujoco.MjvCamera()
  mujoco.mjv_updateScene(model, data, option, None, camera, mujoco.mjtCatBit.mjCAT_ALL, scene)
  records, raw = scene_geoms.views(scene)
  names = [n for n in dir(scene.geoms[0]) if not n.startswith("_")]
  assert sorted(names) == sorted(scene_geoms.GEOM_DTYPE.names)
  n = scene.ngeom
  assert n == model.ngeom
  for i in range(n):
    for name in names:
      value = getattr(scene.geoms[i], name)
      if name == "label":
        value = np.frombuffer(value.encode() + b"\0", np.uint8)
      np.testing.assert_array_equal(np.ravel(records[i][name])[: np.size(value)], np.ravel(value))
  source, target = scene.geoms[n - 1], scene.geoms[0]
  raw[0] = raw[n - 1]
  for name in names:
    np.testing.assert_array_equal(getattr(target, name), getattr(source, name), err_msg=name)


def test_mirror_images_keep_geoms_that_a_plain_frustum_test_would_drop(envs):
  """Culling that ignores the floor's mirror image (as segmentation may) changes RGB pixels at
  some random arm poses, where the culled render stays bitwise the whole scene's: reflections
  reach the frames, the RGB comparisons above would see them, and the mirror test is needed."""
  rng = np.random.default_rng(1)
  env = envs("bin-picking-v3")
  renderer = mujoco.Renderer(env.model, 64, 64)
  culler = culling.SceneCuller(env.model, renderer.scene, 1.0, shadow_map=False)

  def render(camera, cull=None):
    renderer.update_scene(env.data, camera=camera, scene_option=env.cameras.option)
    if cull is not None:
      culler(segmentation=cull == "ignoring mirrors")
    return renderer.render()

  env.reset(0)
  differing = []
  for pose in range(20):
    _random_arm_pose(env, rng)
    for camera in ("gripperPOV", "corner3"):
      whole = render(camera)
      if not np.array_equal(render(camera, "ignoring mirrors"), whole):
        np.testing.assert_array_equal(render(camera, "exact"), whole)
        differing.append((pose, camera))
    if differing:
      break
  renderer.close()
  assert differing, "no pose where ignoring the mirror image changes a frame"
