"""One picture of a task under every appearance a study uses: the canonical scene, the graded test
conditions (sim/appearance.py CONDITIONS) and a few corpus draws, from both cameras.

  python -m controlvla_jax.studies.probes.appearance_preview bin-picking-v3 \
      docs/results/appearance_bin_picking.png
"""

from __future__ import annotations

import argparse
import pathlib

import cv2
import numpy as np

from controlvla_jax.sim import appearance

LABEL_H = 14


def _labelled(image: np.ndarray, text: str) -> np.ndarray:
  bar = np.full((LABEL_H, image.shape[1], 3), 255, np.uint8)
  cv2.putText(bar, text, (2, LABEL_H - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
  return np.concatenate([bar, image], 0)


def preview(task: str, out: str | pathlib.Path, size: int = 96, draws: int = 3, seed: int = 0):
  """Writes a PNG grid: a column per appearance (canonical, each test condition, `draws` corpus
  draws), the wrist camera's row above the corner camera's. Returns the grid, uint8 [H, W, 3]."""
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax.sim import env as env_lib

  columns = []
  with env_lib.MetaWorldEnv(task, image_size=size, seed=seed) as env:
    n = len(env.object_names)
    rng = np.random.default_rng(seed)
    named = [("canonical", appearance.CANONICAL)]
    named += [(c, appearance.condition(c, n)) for c in appearance.CONDITIONS]
    named += [(f"corpus draw {k}", appearance.draw(rng, n)) for k in range(draws)]
    for name, look in named:
      env.set_appearance(look)
      obs = env.reset(seed=seed)
      pair = np.concatenate([obs["wrist_image_left"], obs["exterior_image_1_left"]], 0)
      columns.append(_labelled(pair, name))
  grid = np.concatenate(columns, 1)
  out = pathlib.Path(out)
  out.parent.mkdir(parents=True, exist_ok=True)
  cv2.imwrite(str(out), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
  return grid


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("task")
  parser.add_argument("out")
  parser.add_argument("--size", type=int, default=96)
  args = parser.parse_args(argv)
  preview(args.task, args.out, args.size)
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
