"""The failure classes of studies/probes/grasp_failures.py, on hand-made traces."""

import pytest

from controlvla_jax.studies.probes import grasp_failures


def _trace(closures, grip_cmds, obj_z):
  return [
    {"hand": [0.0, 0.6, 0.1], "obj": [0.0, 0.6, z], "grip_cmd": g, "closure": c}
    for c, g, z in zip(closures, grip_cmds, obj_z, strict=True)
  ]


@pytest.mark.parametrize(
  "success, closures, cmds, obj_z, want",
  [
    (True, [0.0] * 30, [0.0] * 30, [0.02] * 30, "success"),
    (False, [0.0] * 30, [0.0] * 30, [0.02] * 30, "never closed"),
    (False, [0.0] * 5 + [1.0] * 25, [0.0] * 5 + [0.6] * 25, [0.02] * 30, "missed"),
    (False, [0.0] * 5 + [0.74] * 25, [0.0] * 5 + [0.6] * 25, [0.02] * 30, "held, not lifted"),
    # held for fewer steps than HELD_STEPS, then fully closed: the object slipped out
    (False, [0.0] * 5 + [0.74] * 10 + [1.0] * 15, [0.6] * 30, [0.02] * 30, "missed"),
    (False, [0.74] * 30, [0.6] * 30, [0.02] * 10 + [0.06] * 20, "lifted, not placed"),
  ],
)
def test_classify(success, closures, cmds, obj_z, want):
  assert grasp_failures.classify(success, _trace(closures, cmds, obj_z)) == want
