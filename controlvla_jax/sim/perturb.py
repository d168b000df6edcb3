"""Appearance perturbations of a Meta-World scene, for generalization tests without retraining.

The ControlVLA paper evaluates its policies on unseen object colours and a changed background.
`apply(model, task, name)` changes a loaded `mujoco.MjModel` in place, deterministically, and only
in how it looks: colours and materials are not part of the physics, and segmentation renders geom
and site ids, so dynamics and ground-truth masks are those of the unperturbed scene.

- "object_color": every geom and site of the task's objects (`sim/tasks.py`; geom ownership from
  `sim/masks.object_ids`) gets a colour far from its drawn one: the hue turned by 180 degrees
  (saturation and value raised where low), or a vivid palette colour (one hue per object) for
  greys and for whatever stays too close; alpha is kept, so invisible collision geoms stay
  invisible.
- "table_color": the table (body "tablelink": the top, a box, and the frame, a mesh) becomes a flat
  light blue-grey instead of its wood texture; the floor and the metal walls around it are left as
  they are.

A geom or site with a material is drawn with the material's rgba and texture, not its own rgba,
so every changed one loses its material (matid -1), and with it the texture and the material's
specular and reflectance settings. Meta-World's reset does not reload the model, so a change
persists over episodes; applying the same perturbation twice changes the colours again.
"""

from __future__ import annotations

import colorsys
import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from controlvla_jax.sim import masks as sim_masks, tasks as task_lib  # noqa: E402

PERTURBATIONS = ("object_color", "table_color")

TABLE_BODY = "tablelink"
TABLE_RGB = (
  0.6,
  0.65,
  0.72,
)  # flat light blue-grey; the wood it replaces averages (0.44, 0.34, 0.28)
# Hues (in turns) for colourless originals, one per object in task order, and the fallback set.
PALETTE_HUES = (0.08, 0.83, 0.5, 0.15, 0.58, 0.0)
MIN_SATURATION, MIN_VALUE = 0.6, 0.6
GREY_VALUE = 0.85  # value of the palette colour that replaces a grey (greys render dark)
MIN_DISTANCE = 0.35  # RGB distance in [0, 1] units below which a new colour counts as too close


@dataclasses.dataclass(frozen=True)
class Change:
  """What `apply` changed: int arrays of geom and site ids (empty for in-domain)."""

  geoms: np.ndarray
  sites: np.ndarray


def check(name: str | None) -> None:
  """Raises ValueError, listing the valid names, when `name` is neither None nor a perturbation."""
  if name is not None and name not in PERTURBATIONS:
    raise ValueError(
      f"Unknown perturbation {name!r}; choose from {', '.join(PERTURBATIONS)} "
      "(or None for the unperturbed scene)"
    )


def _texture_mean(model: mujoco.MjModel, texid: int) -> np.ndarray:
  size = model.tex_width[texid] * model.tex_height[texid] * model.tex_nchannel[texid]
  start = model.tex_adr[texid]
  pixels = model.tex_data[start : start + size].reshape(-1, model.tex_nchannel[texid])
  return pixels[:, :3].astype(np.float64).mean(0) / 255.0


def drawn_rgba(model: mujoco.MjModel, rgba: np.ndarray, matid: int) -> np.ndarray:
  """The colour a geom or site is drawn with: its material's (times the mean texture colour)."""
  if matid < 0:
    return np.asarray(rgba, np.float64).copy()
  out = model.mat_rgba[matid].astype(np.float64)
  texid = model.mat_texid[matid][mujoco.mjtTextureRole.mjTEXROLE_RGB]
  if texid >= 0:
    out[:3] *= _texture_mean(model, texid)
  return out


def _palette(hue: float, value: float) -> np.ndarray:
  return np.array(colorsys.hsv_to_rgb(hue, 0.85, value))


def shifted_rgb(rgb: np.ndarray, index: int) -> np.ndarray:
  """A colour far from `rgb` float [3] in [0, 1]; `index` picks the hue for colourless ones."""
  rgb = np.clip(np.asarray(rgb, np.float64), 0.0, 1.0)
  h, s, v = colorsys.rgb_to_hsv(*rgb)
  if s >= 0.2:
    new = np.array(colorsys.hsv_to_rgb((h + 0.5) % 1.0, max(s, MIN_SATURATION), max(v, MIN_VALUE)))
  else:
    new = _palette(PALETTE_HUES[index % len(PALETTE_HUES)], max(v, GREY_VALUE))
  if np.linalg.norm(new - rgb) < MIN_DISTANCE:
    options = [_palette(hue, 0.9) for hue in PALETTE_HUES]
    new = max(options, key=lambda c: float(np.linalg.norm(c - rgb)))
  return new


def _object_color(model: mujoco.MjModel, task: str) -> Change:
  ids = sim_masks.object_ids(model, task_lib.get(task).objects)
  geoms = np.flatnonzero(ids.geom_object >= 0)
  sites = np.flatnonzero(ids.site_object >= 0)
  for g in geoms:
    rgba = drawn_rgba(model, model.geom_rgba[g], model.geom_matid[g])
    model.geom_rgba[g] = np.append(shifted_rgb(rgba[:3], ids.geom_object[g]), rgba[3])
    model.geom_matid[g] = -1
  for s in sites:
    rgba = drawn_rgba(model, model.site_rgba[s], model.site_matid[s])
    model.site_rgba[s] = np.append(shifted_rgb(rgba[:3], ids.site_object[s]), rgba[3])
    model.site_matid[s] = -1
  return Change(geoms, sites)


def table_geoms(model: mujoco.MjModel) -> np.ndarray:
  """Geom ids of the table body (visible top and frame, and an invisible collision box)."""
  body = model.body(TABLE_BODY).id
  return np.flatnonzero(model.geom_bodyid == body)


def _table_color(model: mujoco.MjModel, task: str) -> Change:
  del task  # every Meta-World scene has the same table
  geoms = table_geoms(model)
  for g in geoms:
    alpha = drawn_rgba(model, model.geom_rgba[g], model.geom_matid[g])[3]
    model.geom_rgba[g] = (*TABLE_RGB, alpha)
    model.geom_matid[g] = -1
  return Change(geoms, np.zeros(0, np.int64))


_APPLY = {"object_color": _object_color, "table_color": _table_color}


def apply(model: mujoco.MjModel, task: str, name: str | None) -> Change:
  """Applies perturbation `name` (one of PERTURBATIONS; None: none) to `task`'s model in place."""
  check(name)
  if name is None:
    return Change(np.zeros(0, np.int64), np.zeros(0, np.int64))
  return _APPLY[name](model, task)
