"""Ground-truth object masks from MuJoCo segmentation rendering (the simulation's mask provider).

It lives with the simulation (it renders through `sim.camera`) and implements the provider
interface of `objects.masks`; `objects` never imports `sim`.

An object is named by a body or, where the task's target is only a marker, a site. A named body
owns its own geoms and those of all its descendant bodies, except descendants that are named
objects themselves (they own theirs), so masks never overlap: in button-press, "buttonbox" is the
box without "button". Segmentation renders every visible geom and site with its id, and a pixel
belongs to object i when the nearest surface there is one of object i's geoms or sites, so
occlusion is handled exactly.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from controlvla_jax.objects import masks as masks_lib  # noqa: E402
from controlvla_jax.sim import camera as camera_lib  # noqa: E402


@dataclasses.dataclass(frozen=True)
class ObjectIds:
  """Which object each geom and site belongs to: int32 [n_geom], [n_site], -1 for none."""

  names: tuple[str, ...]
  geom_object: np.ndarray
  site_object: np.ndarray


def body_names(model: mujoco.MjModel) -> list[str]:
  return [model.body(i).name for i in range(model.nbody)]


def object_ids(model: mujoco.MjModel, names: Sequence[str]) -> ObjectIds:
  """Resolves object names (bodies first, then sites) to per-geom and per-site object indices."""
  bodies = {name: i for i, name in enumerate(body_names(model)) if name}
  sites = {model.site(i).name: i for i in range(model.nsite)}
  owner = np.full(model.nbody, -1, np.int32)  # named body that owns each body
  site_object = np.full(model.nsite, -1, np.int32)
  for k, name in enumerate(names):
    if name in bodies:
      owner[bodies[name]] = k
    elif name in sites:
      site_object[sites[name]] = k
    else:
      raise ValueError(
        f"{name!r} is neither a body nor a site of this model; bodies: "
        f"{sorted(bodies)}; sites: {sorted(sites)}"
      )
  for b in range(1, model.nbody):  # parents come before children in MuJoCo's body order
    if owner[b] < 0:
      owner[b] = owner[model.body_parentid[b]]
  return ObjectIds(tuple(names), owner[model.geom_bodyid], site_object)


def masks_from_segmentation(segmentation: np.ndarray, ids: ObjectIds) -> np.ndarray:
  """uint8 [N, H, W] object masks from int32 [H, W, 2] (id, type) segmentation."""
  obj_id, obj_type = segmentation[..., 0], segmentation[..., 1]
  label = np.full(obj_id.shape, -1, np.int32)
  is_geom = (obj_type == mujoco.mjtObj.mjOBJ_GEOM) & (obj_id >= 0)
  is_site = (obj_type == mujoco.mjtObj.mjOBJ_SITE) & (obj_id >= 0)
  label[is_geom] = ids.geom_object[obj_id[is_geom]]
  label[is_site] = ids.site_object[obj_id[is_site]]
  n = len(ids.names)
  return (label[None] == np.arange(n, dtype=np.int32)[:, None, None]).astype(np.uint8)


class SimMaskProvider(masks_lib.MaskProvider):
  """MaskProvider that reads the simulator instead of the pixels.

  `track(frame)` returns the masks of the simulator's current state as seen by `camera`, so it is
  only right for the frame rendered from that same state: the environment calls it right after
  rendering each observation. The frame argument is used for its size only.
  """

  def __init__(
    self, model: mujoco.MjModel, data: mujoco.MjData, cameras: camera_lib.Cameras, camera: str
  ):
    self._model, self._data, self._cameras, self.camera = model, data, cameras, camera
    self.ids: ObjectIds | None = None

  def start(self, first_frame: np.ndarray | None, prompt: Sequence[str]) -> None:
    if isinstance(prompt, np.ndarray):
      raise TypeError("SimMaskProvider takes object names (bodies or sites), not boxes or points")
    self.ids = object_ids(self._model, list(prompt))

  def track(self, frame: np.ndarray | None = None) -> np.ndarray:
    if self.ids is None:
      raise RuntimeError("call start() before track()")
    size = self._cameras.size
    if frame is not None and np.shape(frame)[:2] != (size, size):
      raise ValueError(f"frame of shape {np.shape(frame)} does not match the renderer ({size} px)")
    return masks_from_segmentation(self._cameras.segmentation(self._data, self.camera), self.ids)
