"""Appearance of a Meta-World scene: randomized per episode for pre-training corpora, graded and
held out for generalization tests. Only how the scene looks changes (colours, the table's
texture, the lights): physics and ground-truth masks are those of the canonical scene.

An `Appearance` is three things, each a pure function of its parameters:
  object_hues   per task object (mask order) a hue rotation in degrees of its drawn colour; a
                colourless (grey) object takes the palette colour at that hue instead
  table         the table top's texture: "wood" (canonical) or a procedural family and its
                parameters (two colours, a scale), written into the table's own 512 x 512 texture
  light         a gain on the scene lights' diffuse colour and an ambient level

`draw(rng, num_objects)` gives a corpus episode's appearance: hue rotations drawn uniformly
outside +-HUE_MARGIN degrees of the test grades (TEST_HUES), table textures from the training
families only, lights within LIGHT_RANGE. The graded test conditions (`condition(name)`) are kept
out of every corpus by construction: the manipulated object (object 0) alone rotated by exactly
30, 90 or 180 degrees with the containers kept, and the HELD_OUT table families, which no draw
produces. Every appearance has a JSON form, recorded with each corpus episode.
"""

from __future__ import annotations

import colorsys
import dataclasses
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from controlvla_jax.sim import masks as sim_masks, perturb, tasks as task_lib  # noqa: E402

TEST_HUES = (30, 90, 180)  # the graded object-hue conditions, degrees
HUE_MARGIN = 15  # corpus draws stay this far (degrees) from every test grade and its mirror
TRAIN_TABLES = ("stripes", "checker", "tinted_wood")
HELD_OUT_TABLES = ("marble", "grid", "dots")
LIGHT_RANGE = ((0.6, 1.4), (0.0, 0.25))  # diffuse gain, ambient level
TABLE_MATERIAL = "table_wood"


@dataclasses.dataclass(frozen=True)
class Table:
  family: str = "wood"  # "wood" (canonical), a TRAIN_TABLES or a HELD_OUT_TABLES family
  colors: tuple[tuple[float, float, float], ...] = ()  # two RGB colours in [0, 1]
  scale: float = 8.0  # pattern periods across the texture


@dataclasses.dataclass(frozen=True)
class Appearance:
  object_hues: tuple[float, ...] = ()  # degrees per task object; () = canonical colours
  table: Table = Table()
  light_gain: float = 1.0
  ambient: float = 0.0

  def to_json(self) -> dict:
    """Plain JSON values (lists, not tuples): equal to what a manifest reads back."""
    return json.loads(json.dumps(dataclasses.asdict(self)))

  @classmethod
  def from_json(cls, d: dict) -> Appearance:
    t = d.get("table", {})
    table = Table(
      t.get("family", "wood"), tuple(map(tuple, t.get("colors", ()))), t.get("scale", 8.0)
    )
    return cls(
      tuple(d.get("object_hues", ())), table, d.get("light_gain", 1.0), d.get("ambient", 0.0)
    )


CANONICAL = Appearance()


def _allowed_hue(rng: np.random.Generator) -> float:
  """A hue rotation in [0, 360) at least HUE_MARGIN from every test grade (either direction)."""
  banned = [g for h in TEST_HUES for g in (h, 360 - h)]
  while True:
    h = float(rng.uniform(0.0, 360.0))
    if all(min(abs(h - b), 360 - abs(h - b)) >= HUE_MARGIN for b in banned):
      return h


def draw(rng: np.random.Generator, num_objects: int) -> Appearance:
  """A corpus episode's appearance (see the module docstring)."""
  hues = tuple(_allowed_hue(rng) for _ in range(num_objects))
  family = TRAIN_TABLES[int(rng.integers(len(TRAIN_TABLES)))]
  colors = tuple(tuple(float(c) for c in rng.uniform(0.15, 0.95, 3)) for _ in range(2))
  table = Table(family, colors, float(rng.uniform(4.0, 16.0)))
  (g0, g1), (a0, a1) = LIGHT_RANGE
  return Appearance(hues, table, float(rng.uniform(g0, g1)), float(rng.uniform(a0, a1)))


def conflicts(appearance: Appearance) -> list[str]:
  """What of `appearance` comes within reach of a graded test condition: an object hue within
  HUE_MARGIN of a test grade (or its mirror), a HELD_OUT_TABLES texture. [] for every `draw`
  (so a corpus whose recorded appearances all give [] holds no test condition); never [] for a
  `condition`."""
  out = []
  for k, h in enumerate(appearance.object_hues):
    for g in (g for t in TEST_HUES for g in (t, 360 - t)):
      if min(abs(h % 360 - g), 360 - abs(h % 360 - g)) < HUE_MARGIN:
        out.append(f"object {k} hue {h:g} within {HUE_MARGIN} degrees of {g}")
  if appearance.table.family in HELD_OUT_TABLES:
    out.append(f"held-out table {appearance.table.family}")
  return out


APPEARANCES = ("canonical", "random")  # collection settings (sim/collect.py Settings.appearance)


def episode_appearance(settings: dict, seed: int, num_objects: int) -> Appearance:
  """The appearance a collection records episode `seed` with: CANONICAL, or its own draw, a
  pure function of the layout seed (so a resumed or repeated collection draws the same)."""
  mode = settings.get("appearance", "canonical")
  if mode not in APPEARANCES:
    raise ValueError(f"unknown appearance setting {mode!r}; choose from {', '.join(APPEARANCES)}")
  if mode == "canonical":
    return CANONICAL
  return draw(np.random.default_rng([seed, 0xA99E]), num_objects)


CONDITIONS = tuple(f"object_hue_{h}" for h in TEST_HUES) + tuple(
  f"table_{f}" for f in HELD_OUT_TABLES
)
_HELD_OUT_COLORS = ((0.85, 0.85, 0.8), (0.35, 0.4, 0.45))


def condition(name: str, num_objects: int) -> Appearance:
  """A graded test condition by name (CONDITIONS): `object_hue_<deg>` turns object 0 alone,
  `table_<family>` puts a held-out texture on the table."""
  if name not in CONDITIONS:
    raise ValueError(f"unknown appearance condition {name!r}; choose from {', '.join(CONDITIONS)}")
  if name.startswith("object_hue_"):
    return Appearance((float(name.rsplit("_", 1)[1]),) + (0.0,) * (num_objects - 1))
  return Appearance(table=Table(name.removeprefix("table_"), _HELD_OUT_COLORS, 10.0))


def texture(table: Table, size: int = 512) -> np.ndarray:
  """uint8 [size, size, 3]: a procedural table texture of `table`'s family."""
  y, x = (np.mgrid[0:size, 0:size] + 0.5) / size * table.scale
  a, b = (np.asarray(c) for c in table.colors)
  if table.family == "stripes":
    w = (np.floor(x) % 2)[..., None]
  elif table.family == "checker":
    w = ((np.floor(x) + np.floor(y)) % 2)[..., None]
  elif table.family == "tinted_wood":
    w = (0.5 + 0.5 * np.sin(2 * np.pi * (x + 0.3 * np.sin(2 * np.pi * y / 3))))[..., None]
  elif table.family == "marble":
    w = (0.5 + 0.5 * np.sin(2 * np.pi * (x + y) / 2 + 3 * np.sin(2 * np.pi * x / 5)))[..., None]
  elif table.family == "grid":
    w = ((np.abs(x - np.round(x)) < 0.06) | (np.abs(y - np.round(y)) < 0.06))[..., None] * 1.0
  elif table.family == "dots":
    w = ((x - np.floor(x) - 0.5) ** 2 + (y - np.floor(y) - 0.5) ** 2 < 0.08)[..., None] * 1.0
  else:
    raise ValueError(f"unknown table family {table.family!r}")
  return np.round(255 * ((1 - w) * a + w * b)).astype(np.uint8)


class Painter:
  """Applies appearances to one loaded model, restoring the canonical one in between."""

  def __init__(self, model: mujoco.MjModel, task: str):
    self.model, self.task = model, task
    self.ids = sim_masks.object_ids(model, task_lib.get(task).objects)
    self._geom = (model.geom_rgba.copy(), model.geom_matid.copy())
    self._site = (model.site_rgba.copy(), model.site_matid.copy())
    self._light = (model.light_diffuse.copy(), model.light_ambient.copy())
    mat = model.material(TABLE_MATERIAL).id
    self.table_tex = int(model.mat_texid[mat][mujoco.mjtTextureRole.mjTEXROLE_RGB])
    start = model.tex_adr[self.table_tex]
    n = model.tex_width[self.table_tex] * model.tex_height[self.table_tex] * 3
    self._tex = slice(start, start + n)
    self._wood = model.tex_data[self._tex].copy()

  def apply(self, appearance: Appearance) -> bool:
    """Sets the model to `appearance`; returns whether the table's texture changed (a renderer
    made before must then upload it again)."""
    m = self.model
    m.geom_rgba[:], m.geom_matid[:] = self._geom[0], self._geom[1]
    m.site_rgba[:], m.site_matid[:] = self._site[0], self._site[1]
    for k, hue in enumerate(appearance.object_hues):
      if hue % 360:
        self._turn(k, hue)
    m.light_diffuse[:] = self._light[0] * appearance.light_gain
    m.light_ambient[:] = self._light[1] + appearance.ambient
    before = m.tex_data[self._tex].copy()
    if appearance.table.family == "wood":
      m.tex_data[self._tex] = self._wood
    else:
      side = int(m.tex_width[self.table_tex])
      m.tex_data[self._tex] = texture(appearance.table, side).reshape(-1)
    return not np.array_equal(before, m.tex_data[self._tex])

  def _turn(self, k: int, hue: float) -> None:
    m = self.model
    for ids, rgba, matid in (
      (np.flatnonzero(self.ids.geom_object == k), m.geom_rgba, m.geom_matid),
      (np.flatnonzero(self.ids.site_object == k), m.site_rgba, m.site_matid),
    ):
      for i in ids:
        drawn = perturb.drawn_rgba(m, rgba[i], matid[i])
        rgba[i] = np.append(turned(drawn[:3], hue), drawn[3])
        matid[i] = -1


def turned(rgb: np.ndarray, degrees: float) -> np.ndarray:
  """`rgb` with its hue rotated by `degrees`; a colourless one takes the palette colour of that
  hue (a rotation of grey would change nothing)."""
  h, s, v = colorsys.rgb_to_hsv(*np.clip(np.asarray(rgb, np.float64), 0.0, 1.0))
  if s < 0.2:
    return np.array(colorsys.hsv_to_rgb((degrees / 360.0) % 1.0, 0.85, max(v, perturb.GREY_VALUE)))
  return np.array(colorsys.hsv_to_rgb((h + degrees / 360.0) % 1.0, s, v))
