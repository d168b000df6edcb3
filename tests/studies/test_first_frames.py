"""studies/probes/first_frames.py: a study's committed videos against the first frame rendered here."""

import json

import numpy as np

from controlvla_jax.studies.probes import first_frames

TASK = "reach-v3"


def test_first_frames_match_a_video_rendered_here_and_name_one_that_differs(tmp_path, capsys):
  from controlvla_jax.sim import evaluate, video
  from controlvla_jax.sim.env import MetaWorldEnv

  keys = ("wrist_image_left", "exterior_image_1_left")
  with MetaWorldEnv(TASK, image_size=32, render=keys) as env:
    obs = env.reset(evaluate.layout_seed(0, 1))
  frame = np.concatenate([obs[k] for k in keys], 1)
  # A committed video of trial 1: its first frame, then frames the policy's actions made.
  video.write(tmp_path / "videos/run_a" / f"{TASK}_trial001.webm", [frame, frame // 2])
  off = frame.copy()
  off[:8, :8] = 255 - off[:8, :8]  # rendered elsewhere, differently
  video.write(tmp_path / "videos/run_b" / f"{TASK}_trial001.webm", [off, frame])
  args = ["--set", f"results_dir={tmp_path}", "image_size=32", "--out", str(tmp_path / "r.jsonl")]
  assert first_frames.main(args) == 1
  rows = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
  assert [(r["video"], r["pixels_differ"] > 0) for r in rows] == [
    (f"videos/run_a/{TASK}_trial001.webm", False),
    (f"videos/run_b/{TASK}_trial001.webm", True),
  ]
  # The patch, enlarged 3x, and more: the codec's blocks spread a difference around it.
  assert rows[1]["pixels_differ"] >= (8 * 3) ** 2
  assert "1 of 2 first frames equal" in capsys.readouterr().out
