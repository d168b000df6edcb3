"""The study end to end at the smallest scale: collect, pre-train, fine-tune two arms, evaluate
through the server, write the results lines and RESULTS.md; a rerun resumes without redoing."""

import json

import pytest

from controlvla_jax.sim import study as study_lib


@pytest.mark.slow
def test_study_runs_every_stage_and_resumes(tmp_path):
  cfg = study_lib.StudyConfig(
    out_dir=str(tmp_path / "study"),
    pretrain_config="tiny",
    finetune_config="tiny_finetune",
    pretrain_tasks=("reach-v3",),
    pretrain_episodes=2,
    eval_tasks=("button-press-topdown-v3",),
    demos=(2,),
    variants=("controlvla", "dp_scratch"),
    seeds=(0,),
    trials=1,
    pretrain_steps=4,
    finetune_steps=4,
    batch_size=4,
    eval_max_steps=6,
    image_size=32,
    num_videos=0,
  )
  path = study_lib.run(cfg)
  rows = [
    json.loads(line) for line in (tmp_path / "study" / "results.jsonl").read_text().splitlines()
  ]
  assert [r["cell"][2] for r in rows] == ["controlvla", "dp_scratch"]
  assert all(r["trials"] == 1 for r in rows)
  text = path.read_text()
  assert "ControlVLA (`full` mode)" in text and "Diffusion Policy, scratch" in text
  ft = study_lib.finetune_config(cfg, "button-press-topdown-v3", 2, "controlvla", 0)[0]
  assert ft.finetune.mode == "full" and ft.model.object_branch and ft.object_names
  assert ft.data.datasets[0].split == "train[:2]" and ft.model.vision.image_size == 32
  study_lib.run(cfg)  # everything done: nothing is trained or evaluated again
  assert len((tmp_path / "study" / "results.jsonl").read_text().splitlines()) == 2
