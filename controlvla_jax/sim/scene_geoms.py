"""A NumPy view of an `MjvScene`'s geom array, to read and move `mjvGeom` entries in bulk.

The bindings give one `MjvGeom` object per entry, with a field per attribute; reading ~30 of
them field by field per render costs more than the culling it serves, and copying one entry
onto another through them means carrying each of its 20 fields by hand. The view reads the
same memory as a structured array (`GEOM_DTYPE`, the C struct of mjvisualize.h in MuJoCo 3.x)
and as raw bytes, so an entry moves whole: `raw[i] = raw[j]` carries every field, padding
included. The layout is checked against the bindings, field by field, when the view is made.
"""

from __future__ import annotations

import ctypes

import mujoco
import numpy as np

# struct mjvGeom: name, format, byte offset.
_LAYOUT = (
  ("type", "<i4", 0),
  ("dataid", "<i4", 4),
  ("objtype", "<i4", 8),
  ("objid", "<i4", 12),
  ("category", "<i4", 16),
  ("matid", "<i4", 20),
  ("texcoord", "<i4", 24),
  ("segid", "<i4", 28),
  ("size", ("<f4", (3,)), 32),
  ("pos", ("<f4", (3,)), 44),
  ("mat", ("<f4", (9,)), 56),
  ("rgba", ("<f4", (4,)), 92),
  ("emission", "<f4", 108),
  ("specular", "<f4", 112),
  ("shininess", "<f4", 116),
  ("reflectance", "<f4", 120),
  ("label", ("u1", (100,)), 124),
  ("camdist", "<f4", 224),
  ("modelrbound", "<f4", 228),
  ("transparent", "u1", 232),
)
GEOM_DTYPE = np.dtype(
  {
    "names": [f[0] for f in _LAYOUT],
    "formats": [f[1] for f in _LAYOUT],
    "offsets": [f[2] for f in _LAYOUT],
    "itemsize": 236,
  }
)


def views(scene: mujoco.MjvScene) -> tuple[np.ndarray, np.ndarray] | None:
  """(GEOM_DTYPE [maxgeom], uint8 [maxgeom, 236]) views of `scene.geoms`, or None where the
  bindings' layout is not GEOM_DTYPE's. They stay valid while `scene` lives."""
  geoms = scene.geoms
  if len(geoms) < 2 or tuple(geoms[0].mat.shape) != (3, 3):
    return None
  if geoms[1].size.ctypes.data - geoms[0].size.ctypes.data != GEOM_DTYPE.itemsize:
    return None
  address = geoms[0].size.ctypes.data - GEOM_DTYPE.fields["size"][1]
  buffer = (ctypes.c_ubyte * (GEOM_DTYPE.itemsize * len(geoms))).from_address(address)
  records = np.frombuffer(buffer, GEOM_DTYPE)
  raw = np.frombuffer(buffer, np.uint8).reshape(len(geoms), GEOM_DTYPE.itemsize)
  if not _matches(geoms[-1], records[-1]):
    return None
  raw[-1] = 0
  return records, raw


def _matches(geom: mujoco.MjvGeom, record: np.void) -> bool:
  """Writes a distinct value into each of `geom`'s fields through the bindings and checks that
  `record` (the view of the same entry: the scene's last, beyond any ngeom in use) reads it."""
  expected = {}
  for i, (name, form, _) in enumerate(_LAYOUT):
    if name == "label":
      geom.label = "label-check"  # the bytes past the terminating NUL are not written
      expected[name] = np.frombuffer(b"label-check\0", np.uint8)
    elif isinstance(form, tuple):
      value = np.arange(int(np.prod(form[1])), dtype=np.float32) + 0.5 + i
      array = getattr(geom, name)
      array[...] = value.reshape(array.shape)
      expected[name] = value
    else:
      value = i + 0.25 if form == "<f4" else i + 1
      setattr(geom, name, value)
      expected[name] = np.array(value)
  return all(
    np.array_equal(np.ravel(record[name])[: value.size], value.ravel())
    for name, value in expected.items()
  )
