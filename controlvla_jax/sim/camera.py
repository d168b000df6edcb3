"""Offscreen rendering of Meta-World cameras: RGB and segmentation from one `mujoco.Renderer`.

Rendering costs per call, not per pixel, and Meta-World's default shadows and multisampling make
each call about 6x slower; both are switched off before the renderer (and its GL context) exists.
Each render then leaves out the geoms that reach no pixel (`sim/culling.py`: exact view-frustum
culling, mirror images included), which halves a wrist-camera render; `cull=False` renders the
whole scene.
"""

from __future__ import annotations

import ctypes
import glob
import os
import weakref

os.environ.setdefault("MUJOCO_GL", "egl")  # headless by default; set MUJOCO_GL=osmesa to override

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from controlvla_jax.sim import culling  # noqa: E402

WRIST_CAMERA = "gripperPOV"
# The third-person view that keeps every task object in frame most often (98% of layouts and
# episode phases over nine tasks at 64 px, against 83% for "corner" and 91% for "corner2").
DEFAULT_EXTERIOR = "corner3"
# Meta-World mounts its corner cameras upside down. A pinhole camera cannot mirror the scene, so
# the fix is a 180-degree turn of the image (both axes), not a vertical flip.
UPSIDE_DOWN = frozenset({"corner", "corner2", "corner3", "corner4"})


def _bind_mesa_to_its_own_llvm() -> None:
  """Loads Mesa's software GL driver so that it calls its own LLVM, not TensorFlow's.

  Mesa's llvmpipe and TensorFlow both carry LLVM and export its symbols. Without this, rendering
  in a process that imported TensorFlow first crashes inside LLVM (Mesa's calls land in TF's
  copy). With it, TF-then-render works. Render-then-TF still crashes in TF's static
  initializers (Mesa makes its LLVM global), so a process that needs both must import
  TensorFlow before its first render (`data.rlds.import_tf()`), as collection and the tests do.
  """
  if os.environ.get("MUJOCO_GL") != "egl":
    return
  # Mesa's software driver (Debian, Fedora layouts); from Mesa 24.2 on its code is libgallium.
  patterns = (
    "/usr/lib/*/dri/swrast_dri.so",
    "/usr/lib*/dri/swrast_dri.so",
    "/usr/lib/*/libgallium-*.so",
  )
  for path in sorted({p for pattern in patterns for p in glob.glob(pattern)}):
    try:
      ctypes.CDLL(path, mode=os.RTLD_NOW | os.RTLD_LOCAL | os.RTLD_DEEPBIND)
    except OSError:
      pass  # another Mesa layout; rendering itself still works


def upright(image: np.ndarray, camera: str) -> np.ndarray:
  """Turns a [H, W, ...] image from `camera` upright (a copy when it turns, else the input)."""
  return np.ascontiguousarray(image[::-1, ::-1]) if camera in UPSIDE_DOWN else image


class Cameras:
  """Renders any named camera of one model at `size` x `size` pixels.

  One renderer serves every camera and both modes; segmentation is switched on only for the call
  that needs it. `option` is the scene option used by every render, so RGB frames and masks always
  see the same geom groups. `cull` (settable at any time) drops the scene's geoms outside the
  view before each render, which changes no pixel (sim/culling.py); `dropped` is how many the
  last render dropped.
  """

  def __init__(self, model: mujoco.MjModel, size: int, cull: bool = True):
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
    model.vis.global_.offheight = max(model.vis.global_.offheight, size)
    self.names = tuple(model.camera(i).name for i in range(model.ncam))
    self.size = size
    self.option = mujoco.MjvOption()
    self.model = model
    self.cull, self.dropped = cull, 0
    _bind_mesa_to_its_own_llvm()
    self._start()

  def _start(self) -> None:
    self._renderer = mujoco.Renderer(self.model, self.size, self.size)
    shadow_map = self.model.vis.quality.shadowsize > 0  # what the new context was made with
    aspect = self._renderer.width / self._renderer.height
    self._culler = culling.SceneCuller(self.model, self._renderer.scene, aspect, shadow_map)
    # Frees the GL context when this object goes, or at exit at the latest: EGL torn down by the
    # interpreter before the renderer's own __del__ runs prints errors.
    self._finalizer = weakref.finalize(self, self._renderer.close)

  def reload(self) -> None:
    """A new renderer for the model as it is now: textures are uploaded when a renderer starts,
    so a texture written since (sim/appearance.py) needs one (a few ms; colours and lights do
    not)."""
    self._finalizer()
    self._start()

  def check(self, camera: str) -> None:
    """Raises ValueError naming the model's cameras when `camera` is not one of them."""
    if camera not in self.names:
      raise ValueError(f"Unknown camera {camera!r}; this model has {', '.join(self.names)}")

  def _update(self, data: mujoco.MjData, camera: str, segmentation: bool) -> None:
    self.check(camera)
    self._renderer.update_scene(data, camera=camera, scene_option=self.option)
    self.dropped = self._culler(segmentation) if self.cull else 0

  def rgb(self, data: mujoco.MjData, camera: str) -> np.ndarray:
    """Returns uint8 [S, S, 3], upright."""
    self._update(data, camera, segmentation=False)
    return upright(self._renderer.render(), camera)

  def segmentation(self, data: mujoco.MjData, camera: str) -> np.ndarray:
    """Returns int32 [S, S, 2], upright: (object id, mjtObj type) per pixel, -1 for background."""
    self._update(data, camera, segmentation=True)
    self._renderer.enable_segmentation_rendering()
    try:
      return upright(self._renderer.render(), camera)
    finally:
      self._renderer.disable_segmentation_rendering()

  def close(self) -> None:
    self._finalizer()
