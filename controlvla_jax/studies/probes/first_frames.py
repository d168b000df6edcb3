"""Does this machine render what the machine that made a study's videos rendered?

Frame 0 of a rollout video is the layout's reset observation, before the policy has acted, so it
depends on the renderer, MuJoCo and Meta-World alone. For each committed video of a study
(`<results>/videos/<run>/<task>_trial<i>.webm`, trial i of the first training seed), this renders
that layout's first frame here, writes it through the same encoder (sim/video.py: a clip's first
frame decodes alike whatever follows it), and compares the decoded pixels. Equal frames on every
video are evidence that data collected here is the data the study collected (the study's
`data.json` digests are the exact check, for data collected since they were recorded); the
codec hides differences smaller than its quantization. The sim_study clips committed before the
switch to WebM were re-encoded from GIFs, so their first frames carry the GIF palette too and
match only approximately: first_frames.jsonl holds the check made on those GIFs.

  python -m controlvla_jax.studies.probes.first_frames --config sim_study
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys
import tempfile

import numpy as np


def main(argv=None) -> int:
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax import config as config_lib
  from controlvla_jax.data import rlds
  from controlvla_jax.sim import evaluate, video
  from controlvla_jax.sim.env import MetaWorldEnv

  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--config", default="sim_study", help="the study whose videos to check")
  p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="study overrides")
  p.add_argument("--out", help="write the per-video result as JSON lines here")
  args = p.parse_args(argv)
  study = config_lib.override(config_lib.load(args.config), args.set)
  rlds.import_tf()  # before any rendering (sim/camera.py)
  keys = ("wrist_image_left", "exterior_image_1_left")
  clips = sorted((study.results / "videos").glob(f"*/*_trial*{video.SUFFIX}"))
  if not clips:
    print(f"no videos under {study.results / 'videos'}", file=sys.stderr)
    return 2
  rows = []
  for clip in clips:
    task, trial = re.fullmatch(r"(.+)_trial(\d+)", clip.stem).groups()
    layout = evaluate.layout_seed(study.seeds[0], int(trial))  # in-domain, the first seed
    with MetaWorldEnv(task, camera=study.camera, image_size=study.image_size, render=keys) as env:
      obs = env.reset(layout)
    frame = np.concatenate([obs[k] for k in keys if k in obs], 1)
    with tempfile.TemporaryDirectory() as d:
      here = video.read(video.write(pathlib.Path(d) / f"f{video.SUFFIX}", [frame]))[0]
    there = video.read(clip, limit=1)[0]
    same_shape = here.shape == there.shape
    differ = int(np.count_nonzero(np.abs(here.astype(int) - there).max(-1))) if same_shape else -1
    rows.append(
      {
        "video": str(clip.relative_to(study.results)),
        "layout_seed": layout,
        "pixels_differ": differ,
      }
    )
    print(
      f"{rows[-1]['video']}: layout {layout}, "
      + ("equal" if differ == 0 else f"{differ} px differ")
    )
  equal = sum(r["pixels_differ"] == 0 for r in rows)
  print(f"\n{equal} of {len(rows)} first frames equal the committed videos'")
  if args.out:
    pathlib.Path(args.out).write_text("".join(json.dumps(r) + "\n" for r in rows))
  return 0 if equal == len(rows) else 1


if __name__ == "__main__":
  sys.exit(main())
