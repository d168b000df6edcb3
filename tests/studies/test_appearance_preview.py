"""studies/probes/appearance_preview.py: a column per appearance, both cameras stacked."""

import pytest

pytest.importorskip("metaworld")

from controlvla_jax.sim import appearance  # noqa: E402
from controlvla_jax.studies.probes import appearance_preview  # noqa: E402


def test_preview_draws_a_column_per_appearance(tmp_path):
  grid = appearance_preview.preview("bin-picking-v3", tmp_path / "p.png", size=32, draws=1)
  columns = 1 + len(appearance.CONDITIONS) + 1
  assert grid.shape == (2 * 32 + appearance_preview.LABEL_H, columns * 32, 3)
  assert (tmp_path / "p.png").stat().st_size > 0
