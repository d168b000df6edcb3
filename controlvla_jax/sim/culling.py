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
  through that face meets the box. Segmentation skips the pass and ignores mirror images.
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

import math
import typing
import warnings

import mujoco
import numpy as np

from controlvla_jax.sim import scene_geoms

_G = mujoco.mjtGeom
# What each geom type is to the culling, by type id: how its bound is taken, or why it stays.
_KEPT, _UNIT_SHAPE, _CAPSULE, _MESH, _UNSAFE = range(5)
_KIND = np.full(int(_G.mjGEOM_NONE) + 1, _KEPT, np.int8)
_KIND[
  [int(t) for t in (_G.mjGEOM_SPHERE, _G.mjGEOM_ELLIPSOID, _G.mjGEOM_CYLINDER, _G.mjGEOM_BOX)]
] = _UNIT_SHAPE
_KIND[int(_G.mjGEOM_CAPSULE)] = _CAPSULE
_KIND[int(_G.mjGEOM_MESH)] = _MESH
_KIND[[int(_G.mjGEOM_TRIANGLE), int(_G.mjGEOM_HFIELD)]] = _UNSAFE  # may read GL state left before
_MIRROR = np.zeros_like(_KIND, bool)
_MIRROR[[int(_G.mjGEOM_PLANE), int(_G.mjGEOM_BOX)]] = True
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
    types = np.clip(geoms["type"], 0, _KIND.size - 1)
    kind = _KIND[types]
    view = self._view()
    if view is None or (kind == _UNSAFE).any():
      return 0
    radius = self._radii(geoms, kind)
    centers = geoms["pos"].astype(np.float64)
    mirrors = _MIRROR[types] & (geoms["reflectance"] > 0)
    visible = ~np.isfinite(radius) | mirrors | _meets(view, centers, radius)
    if visible.all():
      return 0
    if flags[mujoco.mjtRndFlag.mjRND_REFLECTION] and not segmentation:
      occlusion = self._boxes_watertight and not flags[mujoco.mjtRndFlag.mjRND_WIREFRAME]
      for point, normal in _reflectors(geoms[mirrors], view.eye):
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

  def _radii(self, geoms: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """float64 [n]: a bounding radius about `pos` per geom, with margin; inf where it stays."""
    size = geoms["size"].astype(np.float64)
    norm = np.sqrt((size * size).sum(axis=1))
    radius = np.where(kind == _UNIT_SHAPE, norm, np.inf)
    radius = np.where(kind == _CAPSULE, norm + size.max(axis=1), radius)
    dataid = geoms["dataid"]
    mesh = (kind == _MESH) & (dataid >= 0)
    radius[mesh] = self._mesh_radius[dataid[mesh] // 2]
    radius[(geoms["rgba"][:, 3] < 1.0) | (geoms["label"][:, 0] != 0)] = np.inf
    return radius * _RADIUS_MARGIN[0] + _RADIUS_MARGIN[1]

  def _view(self) -> View | None:
    """The mono view `mjr_render` draws, or None where it is not a plain perspective one.
    (Plain floats: NumPy's per-call cost on 3-vectors is most of the culling's otherwise.)"""
    scene = self._scene
    a, b = scene.camera[0], scene.camera[1]
    if scene.stereo or scene.enabletransform or a.orthographic or b.orthographic:
      return None
    near = 0.5 * (a.frustum_near + b.frustum_near)
    if not near > 0:
      return None
    eye = _mix(a.pos.tolist(), 0.5, b.pos.tolist(), 0.5)
    forward = _unit(_mix(a.forward.tolist(), 1.0, b.forward.tolist(), 1.0))
    up = _mix(a.up.tolist(), 1.0, b.up.tolist(), 1.0)
    up = _unit(_mix(up, 1.0, forward, -_dot(up, forward)))
    right = _unit(_cross3(forward, up))
    up = _unit(_cross3(right, forward))
    bottom = 0.5 * (a.frustum_bottom + b.frustum_bottom)
    top = 0.5 * (a.frustum_top + b.frustum_top)
    center = 0.5 * (a.frustum_center + b.frustum_center)
    width = 0.5 * (a.frustum_width + b.frustum_width)
    half = width if width else 0.5 * self._aspect * (top - bottom)
    grow_x, grow_y = _FRUSTUM_MARGIN * half, _FRUSTUM_MARGIN * 0.5 * (top - bottom)
    left, right_x = center - half - grow_x, center + half + grow_x
    bottom, top = bottom - grow_y, top + grow_y
    # Inward normals in eye coordinates (x right, y up, z forward): n x <= r z, n x >= l z, ...
    local = ((-near, 0, right_x), (near, 0, -left), (0, -near, top), (0, near, -bottom))
    planes = [_unit(_mix(_mix(right, x, up, y), 1.0, forward, z)) for x, y, z in local]
    slack = _FRUSTUM_MARGIN * min(half, 0.5 * (top - bottom)) / near
    far = 0.5 * (a.frustum_far + b.frustum_far)
    axes = np.array([right, up, forward])
    return View(np.array(eye), axes, near, far, np.array(planes), slack)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """a x b over the last axis (np.cross's generality costs more than the product here)."""
  a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
  b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
  return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _mix(a: list, x: float, b: list, y: float) -> list:
  """x a + y b, for 3-vectors as lists."""
  return [x * a[0] + y * b[0], x * a[1] + y * b[1], x * a[2] + y * b[2]]


def _dot(a: list, b: list) -> float:
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross3(a: list, b: list) -> list:
  return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _unit(v: list) -> list:
  length = math.sqrt(_dot(v, v))
  return [x / length for x in v]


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


def _reflectors(candidates: np.ndarray, eye: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
  """(point [3], unit normal [3]) of each plane the reflection pass may mirror about: those of
  the `candidates` (planes and boxes with reflectance > 0, in scene order) for the first
  reflective geom whose front the eye is not definitely behind."""
  planes = []
  rows = zip(
    candidates["type"].tolist(),
    candidates["rgba"][:, 3].tolist(),
    candidates["pos"].tolist(),
    candidates["mat"][:, [2, 5, 8]].tolist(),
    candidates["size"][:, 2].tolist(),
    strict=True,
  )
  eye = eye.tolist()
  for kind, alpha, point, normal, height in rows:
    if alpha < 0.995:
      continue  # transparent, so not reflective
    plane = kind == _G.mjGEOM_PLANE
    if not plane:
      point = _mix(point, 1.0, normal, height)  # a box mirrors about its +Z face
    side = _dot(_mix(eye, 1.0, point, -1.0), normal)
    if plane and side < -_SIDE_EPS:
      continue  # a plane seen from behind is transparent
    if side >= -_SIDE_EPS:
      planes.append((np.array(point), np.array(_unit(normal))))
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
  corners = boxes["pos"].astype(np.float64)[:, None] + local @ mat.transpose(0, 2, 1)
  depth = (corners - view.eye) @ view.axes[2]
  ok = (depth > view.near * 1.01).all(1) & (depth < view.far * 0.99).all(1)
  ok &= ((corners - point) @ normal >= _CLEARANCE).all(1)
  rays = corners[ok][:, _FACES] - view.eye  # [b, 6, 4, 3]
  edges = _cross(rays, np.roll(rays, -1, axis=2)).reshape(-1, 4, 3)
  inward = (edges * rays.reshape(-1, 4, 3).mean(axis=1)[:, None]).sum(axis=2)
  length = np.linalg.norm(edges, axis=2)
  usable = (length > 1e-12).all(1)  # a face seen edge-on has no pyramid
  edges = edges[usable] * (np.sign(inward[usable]) / length[usable])[..., None]
  return edges


def _within(view: View, outlines: np.ndarray, centers: np.ndarray, radius: np.ndarray):
  """bool [n]: whether each sphere lies inside one of the pyramids `outlines` [k, 4, 3],
  `view.slack` clear of its sides."""
  offset = centers - view.eye
  distance = (offset @ outlines.reshape(-1, 3).T).reshape(len(offset), -1, 4)
  clear = radius + view.slack * np.linalg.norm(offset, axis=1)
  return (distance >= clear[:, None, None]).all(axis=2).any(axis=1)
