"""Exact view-frustum culling of a `mujoco.Renderer` scene: geoms that cannot reach a pixel go.

Mesa's llvmpipe transforms every vertex of every geom it is given, in view or not, so a render
costs what the scene's meshes cost (the Sawyer arm's links are most of Meta-World's 67k faces)
whatever the image size. After `update_scene`, `SceneCuller` compacts `scene.geoms` in place,
keeping the order of what stays, and lowers `scene.ngeom`.

Why no pixel changes, from MuJoCo's `mjr_render` (3.3, render_gl3.c):
- A geom is drawn at `pos + mat @ v` for the vertices v of its mesh, or of a unit shape scaled
  by `size` (the built-in sphere, cylinder and box lie in [-1, 1]^3; a capsule's caps reach its
  mean radius past `size[2]`). A bounding sphere outside one side plane of the view frustum
  holds every vertex, so the geom yields no fragment.
- The frustum is the one a mono view is drawn with: the average of `scene.camera[0]` and `[1]`
  (`mjv_averageCamera`), `glFrustum` of its left/right/bottom/top at `near`, the half-width from
  the viewport's aspect when `frustum_width` is 0, and `mjr_lookAt`'s eye axes. Only the four
  side planes are used (they meet at the eye and bound a pyramid in front of it), each pushed
  out by 5% of the frustum's extent, and every radius gets 1% + 0.1 mm more.
- The reflection pass first draws the scene mirrored (`mjr_reflect`) about the first reflective
  geom (a plane, or a box's +Z face; opaque, reflectance > 0; a plane the eye is behind counts
  as transparent), where the camera is in front of it. The candidates for that geom stay, so
  which one it is does not change, and a geom goes only if its sphere mirrored about each is out
  of view too, or hidden: mirrored fragments lie beyond the mirror plane (a clip plane) and the
  pass writes depth, so at a pixel where an opaque, non-reflective box that lies wholly on the
  eye's side of the plane (1 mm clear) and past `near` is drawn later, that box or something
  nearer wins the depth test whatever the mirror image left there. A mirrored sphere inside the
  pyramid from the eye over one face of such a box (shrunk by ~1.5 px) is hidden: every ray
  through that face meets the box. Segmentation
  skips the pass and ignores mirror images.
- The shadow pass draws every geom from each light: with a shadow map nothing is culled
  (`Cameras` builds its renderers with `shadowsize = 0`, so there is none).
- Everything else stays: planes, height fields, lines, arrows, flexes, skins, geoms with a label
  (text is drawn at `pos`) and any geom not fully opaque (transparent ones are depth-sorted).
  Each drawn geom sets the GL state it reads (colour, material, texture, a normal per vertex), so
  leaving one out does not change the next; a scene holding a triangle geom (it reads the
  current normal) or a height field is left as it is.
- The kept geoms keep their order, so depth ties resolve as before. `mujoco.Renderer` maps
  segmentation colours back through `scene.geoms[:ngeom]`'s `segid`, so the kept geoms are
  renumbered to their new index (segid is read by segmentation only).
"""

from __future__ import annotations

import typing
import warnings

import mujoco
import numpy as np

from controlvla_jax.sim import scene_geoms

_G = mujoco.mjtGeom
_UNIT_SHAPES = (_G.mjGEOM_SPHERE, _G.mjGEOM_ELLIPSOID, _G.mjGEOM_CYLINDER, _G.mjGEOM_BOX)
_UNSAFE = (_G.mjGEOM_TRIANGLE, _G.mjGEOM_HFIELD)  # may read GL state a previous geom left
_MIRRORS = (_G.mjGEOM_PLANE, _G.mjGEOM_BOX)
_FRUSTUM_MARGIN = 0.05  # of the frustum's half-extent, each side; also the occluders' shrink
_RADIUS_MARGIN = (1.01, 1e-4)  # radius * a + b
_SIDE_EPS = 1e-5  # metres: nearer a mirror plane than this, the eye's side is taken as unknown
_CLEARANCE = 1e-3  # metres: an occluding box's distance from the mirror plane, at least


class View(typing.NamedTuple):
  eye: np.ndarray  # float64 [3]
  axes: np.ndarray  # float64 [3, 3]: rows right, up, forward (mjr_lookAt's s, u, f)
  near: float
  far: float
  planes: np.ndarray  # float64 [4, 3]: inward unit normals of the widened side planes
  slack: float  # the occluders' shrink, as a sine


class SceneCuller:
  """Culls one renderer's scene in place (see the module docstring).

  Args:
    model: the model the renderer draws (its meshes' extents are read once, here).
    scene: the renderer's `MjvScene`.
    aspect: viewport width / height.
    shadow_map: whether the renderer's context has a shadow map (then nothing is culled).
  """

  def __init__(
    self, model: mujoco.MjModel, scene: mujoco.MjvScene, aspect: float, shadow_map: bool
  ):
    self._scene, self._aspect, self._shadow_map = scene, float(aspect), shadow_map
    self._mesh_radius = _mesh_radii(model)
    # A box is drawn as numquads^2 quads a face; its outline has no crack where they meet
    # exactly at the corners (d * numquads - 1 == 1 in float, as render_context.c computes it).
    quads = np.float32(model.vis.quality.numquads)
    self._boxes_watertight = bool(np.float32(2) / quads * quads - np.float32(1) == 1)
    views = scene_geoms.views(scene)
    if views is None:
      warnings.warn("mjvGeom layout is not scene_geoms.GEOM_DTYPE: no culling", stacklevel=2)
    self._records, self._raw = views or (None, None)
    self.enabled = views is not None

  def __call__(self, segmentation: bool) -> int:
    """Drops the scene's geoms that reach no pixel; returns how many it dropped."""
    scene, n = self._scene, self._scene.ngeom
    flags = scene.flags
    if not self.enabled or n == 0 or (self._shadow_map and flags[mujoco.mjtRndFlag.mjRND_SHADOW]):
      return 0
    geoms = self._records[:n]
    view = self._view()
    if view is None or _is(geoms["type"], _UNSAFE).any():
      return 0
    radius = self._radii(geoms)
    centers = geoms["pos"].astype(np.float64)
    mirrors = _is(geoms["type"], _MIRRORS) & (geoms["reflectance"] > 0)
    visible = ~np.isfinite(radius) | mirrors | _meets(view, centers, radius)
    if visible.all():
      return 0
    if flags[mujoco.mjtRndFlag.mjRND_REFLECTION] and not segmentation:
      occlusion = self._boxes_watertight and not flags[mujoco.mjtRndFlag.mjRND_WIREFRAME]
      for point, normal in _reflectors(geoms, view.eye):
        mirrored = centers - 2.0 * np.outer((centers - point) @ normal, normal)
        shown = ~visible & _meets(view, mirrored, radius)
        if occlusion and shown.any():
          outlines = _occluders(geoms, visible, view, point, normal)
          shown[shown] = ~_within(view, outlines, mirrored[shown], radius[shown])
        visible |= shown
    if visible.all():
      return 0
    keep = np.flatnonzero(visible)
    self._raw[: keep.size] = self._raw[keep]
    segid = self._records["segid"][: keep.size]
    segid[:] = np.where(segid >= 0, np.arange(keep.size), -1)
    scene.ngeom = int(keep.size)
    return n - int(keep.size)

  def _radii(self, geoms: np.ndarray) -> np.ndarray:
    """float64 [n]: a bounding radius about `pos` per geom, with margin; inf where it stays."""
    types, size = geoms["type"], geoms["size"].astype(np.float64)
    radius = np.full(types.shape, np.inf)
    norm = np.linalg.norm(size, axis=1)
    unit = _is(types, _UNIT_SHAPES)
    radius[unit] = norm[unit]
    capsule = types == _G.mjGEOM_CAPSULE
    radius[capsule] = norm[capsule] + size[capsule].max(axis=1)
    mesh = (types == _G.mjGEOM_MESH) & (geoms["dataid"] >= 0)
    radius[mesh] = self._mesh_radius[geoms["dataid"][mesh] // 2]
    plain = (geoms["rgba"][:, 3] >= 1.0) & (geoms["label"][:, 0] == 0)
    radius[~plain] = np.inf
    return radius * _RADIUS_MARGIN[0] + _RADIUS_MARGIN[1]

  def _view(self) -> View | None:
    """The mono view `mjr_render` draws, or None where it is not a plain perspective one."""
    scene = self._scene
    cams = scene.camera[0], scene.camera[1]
    if scene.stereo or scene.enabletransform or any(c.orthographic for c in cams):
      return None

    def mean(name):
      return 0.5 * (np.float64(getattr(cams[0], name)) + np.float64(getattr(cams[1], name)))

    near, far = mean("frustum_near"), mean("frustum_far")
    if not near > 0:
      return None
    forward = _unit(mean("forward"))
    up = mean("up")
    right = _unit(_cross(forward, _unit(up - (up @ forward) * forward)))
    up = _unit(_cross(right, forward))
    bottom, top, center = mean("frustum_bottom"), mean("frustum_top"), mean("frustum_center")
    width = mean("frustum_width")
    half = width if width else 0.5 * self._aspect * (top - bottom)
    grow_x, grow_y = _FRUSTUM_MARGIN * half, _FRUSTUM_MARGIN * 0.5 * (top - bottom)
    left, right_x = center - half - grow_x, center + half + grow_x
    bottom, top = bottom - grow_y, top + grow_y
    # Inward normals in eye coordinates (x right, y up, z forward): n x <= r z, n x >= l z, ...
    local = np.array([[-near, 0, right_x], [near, 0, -left], [0, -near, top], [0, near, -bottom]])
    axes = np.stack([right, up, forward])
    planes = local @ axes
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    slack = _FRUSTUM_MARGIN * min(half, 0.5 * (top - bottom)) / near
    return View(mean("pos"), axes, float(near), float(far), planes, float(slack))


def _is(types: np.ndarray, group: tuple) -> np.ndarray:
  return (types[:, None] == np.array(group, np.int32)).any(axis=1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """a x b over the last axis (np.cross's generality costs more than the product here)."""
  a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
  b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
  return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
  return v / np.linalg.norm(v)


def _mesh_radii(model: mujoco.MjModel) -> np.ndarray:
  """float64 [nmesh]: each mesh's largest vertex distance from its frame's origin."""
  if model.nmesh == 0:
    return np.zeros(0)
  norms = np.linalg.norm(model.mesh_vert.astype(np.float64), axis=1)
  return np.maximum.reduceat(norms, model.mesh_vertadr)


def _meets(view: View, centers: np.ndarray, radius: np.ndarray) -> np.ndarray:
  """bool [n]: whether each sphere reaches inside all four widened side planes."""
  distance = (centers - view.eye) @ view.planes.T  # [n, 4], positive inside
  return (distance >= -radius[:, None]).all(axis=1)


def _reflectors(geoms: np.ndarray, eye: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
  """(point [3], unit normal [3]) of each plane the reflection pass may mirror about: those of
  the candidates for the first reflective geom, in scene order, whose front the eye is not
  definitely behind."""
  planes = []
  candidates = _is(geoms["type"], _MIRRORS) & (geoms["reflectance"] > 0)
  for geom in geoms[candidates]:
    if np.float64(geom["rgba"][3]) < 0.995:
      continue  # transparent, so not reflective
    normal = geom["mat"].astype(np.float64)[[2, 5, 8]]
    point = geom["pos"].astype(np.float64)
    side = (eye - point) @ normal
    plane = geom["type"] == _G.mjGEOM_PLANE
    if plane and side < -_SIDE_EPS:
      continue  # a plane seen from behind is transparent
    if not plane:
      point = point + np.float64(geom["size"][2]) * normal
      side = (eye - point) @ normal
    if side >= -_SIDE_EPS:
      planes.append((point, normal / np.linalg.norm(normal)))
    if not plane or side > _SIDE_EPS:
      break  # this one is reflective for certain: no later geom is
  return planes


# A box's corners, index x * 4 + y * 2 + z for signs (-, +), and its faces as corner cycles.
_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
_FACES = np.array(
  [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
)


def _occluders(geoms: np.ndarray, kept: np.ndarray, view: View, point, normal) -> np.ndarray:
  """Inward unit normals [k, 4, 3] of the planes through the eye and the edges of each face of
  every box that hides what the mirror pass draws behind it (a ray through a face meets the
  box): opaque, not reflective, kept, past `near`, wholly `_CLEARANCE` on the eye's side."""
  boxes = geoms[
    kept
    & (geoms["type"] == _G.mjGEOM_BOX)
    & (geoms["rgba"][:, 3] >= 1.0)
    & (geoms["reflectance"] == 0)
  ]
  mat = boxes["mat"].astype(np.float64).reshape(-1, 3, 3)
  local = _SIGNS[None] * boxes["size"].astype(np.float64)[:, None]  # [b, 8, 3]
  corners = boxes["pos"].astype(np.float64)[:, None] + np.einsum("bij,bkj->bki", mat, local)
  depth = (corners - view.eye) @ view.axes[2]
  ok = (depth > view.near * 1.01).all(1) & (depth < view.far * 0.99).all(1)
  ok &= ((corners - point) @ normal >= _CLEARANCE).all(1)
  rays = corners[ok][:, _FACES] - view.eye  # [b, 6, 4, 3]
  edges = _cross(rays, np.roll(rays, -1, axis=2)).reshape(-1, 4, 3)
  inward = np.einsum("fkj,fj->fk", edges, rays.reshape(-1, 4, 3).mean(axis=1))
  length = np.linalg.norm(edges, axis=2)
  usable = (length > 1e-12).all(1)  # a face seen edge-on has no pyramid
  edges = edges[usable] * (np.sign(inward[usable]) / length[usable])[..., None]
  return edges


def _within(view: View, outlines: np.ndarray, centers: np.ndarray, radius: np.ndarray):
  """bool [n]: whether each sphere lies inside one of the pyramids `outlines` [k, 4, 3],
  `view.slack` clear of its sides."""
  offset = centers - view.eye
  distance = np.einsum("nj,fkj->nfk", offset, outlines)
  clear = radius + view.slack * np.linalg.norm(offset, axis=1)
  return (distance >= clear[:, None, None]).all(axis=2).any(axis=1)
