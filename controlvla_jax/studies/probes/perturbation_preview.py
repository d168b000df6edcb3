"""A picture of the appearance perturbations (sim/perturb.py): one layout of a task, in-domain and
under each perturbation side by side, wrist camera above and exterior camera below, as a PNG.

  python -m controlvla_jax.studies.probes.perturbation_preview --task bin-picking-v3 \
      --out docs/results/perturbations_bin_picking.png
"""

from __future__ import annotations

import argparse
import pathlib


def render(task: str, perturbation: str | None, seed: int, size: int):
  """(wrist, exterior) uint8 [S, S, 3] images of layout `seed` under `perturbation`."""
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax.sim import env as env_lib

  with env_lib.MetaWorldEnv(
    task,
    image_size=size,
    render=("wrist_image_left", "exterior_image_1_left"),
    perturbation=perturbation,
  ) as env:
    obs = env.reset(seed)
  return obs["wrist_image_left"], obs["exterior_image_1_left"]


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--task", default="bin-picking-v3")
  parser.add_argument("--seed", type=int, default=0, help="the layout seed")
  parser.add_argument("--size", type=int, default=224, help="image side in pixels")
  parser.add_argument("--out", default="docs/results/perturbations_bin_picking.png")
  args = parser.parse_args(argv)

  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from controlvla_jax.data import rlds
  from controlvla_jax.sim import perturb

  rlds.import_tf()  # before the first render (see sim/camera.py)
  variants = (None, *perturb.PERTURBATIONS)
  fig, axes = plt.subplots(2, len(variants), figsize=(3 * len(variants), 6.3), squeeze=False)
  for col, name in enumerate(variants):
    images = render(args.task, name, args.seed, args.size)
    for row, (image, camera) in enumerate(zip(images, ("wrist", "exterior"), strict=True)):
      ax = axes[row, col]
      ax.imshow(image)
      ax.set_xticks([])
      ax.set_yticks([])
      if row == 0:
        ax.set_title(name or "in-domain")
      if col == 0:
        ax.set_ylabel(camera)
  fig.suptitle(f"{args.task}, layout seed {args.seed}")
  fig.tight_layout()
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out, dpi=100)
  print(f"wrote {out}")


if __name__ == "__main__":
  main()
