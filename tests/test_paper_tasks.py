"""The paper's eight task configs: Table 1's facts, the released recipe, and what `info` prints."""

import pytest

from controlvla_jax import config as config_lib, experiments
from controlvla_jax.cli import main

NAMES = (
  "rearrange_cup",
  "organize_toy",
  "organize_scissors",
  "open_cabinet",
  "fold_clothes",
  "pour_cubes",
  "organize_multi_objs",
  "replace_obj_in_drawer",
)


def test_the_eight_tasks_and_no_placeholders():
  assert tuple(experiments.PAPER_TASKS) == NAMES
  assert config_lib._arguments(config_lib.CONFIG_DIR / "finetune.py") == NAMES  # one family
  assert config_lib.get("finetune:organize_toy") == config_lib.get("finetune_organize_toy")
  assert {n for n in config_lib.available() if n.startswith("finetune_")} == {
    f"finetune_{n}" for n in NAMES
  }
  assert (
    sum(t.demos for t in experiments.PAPER_TASKS.values()) == 14 + 20 + 15 + 11 + 16 + 19 + 25 + 25
  )


@pytest.mark.parametrize("name", NAMES)
def test_config_is_the_released_recipe(name):
  task = experiments.PAPER_TASKS[name]
  cfg = config_lib.get(f"finetune_{name}")
  assert cfg.task == task.instruction and cfg.object_names == task.objects
  assert cfg.model.object_branch and cfg.model.objects.num_objects == len(task.objects)
  assert cfg.finetune.mode == "full" and cfg.optim.grad_clip == 0
  assert (cfg.optim.lr, cfg.optim.vision_lr, cfg.optim.warmup_steps) == (1e-4, 3e-5, 1000)
  assert cfg.data.batch_size == 64
  assert cfg.train.epochs == 801 and cfg.train.policy_weights == "raw"
  assert cfg.train.steps == -(-801 * task.demos * 20 * 60 // 64)  # the estimate before the data
  d = cfg.data
  assert (d.frame_stride, d.start_pose, d.start_pose_noise, d.repeat_frame_prob) == (
    3,
    "episode",
    0.05,
    0.5,
  )
  assert cfg.model.vision.quick_gelu is False and cfg.model.vision_proj == "identity"
  assert not cfg.model.denoiser.causal_self_attention


def test_info_prints_the_task(capsys):
  assert main(["info", "--config", "finetune_organize_toy"]) == 0
  out = capsys.readouterr().out
  for text in (
    "Pick up the green toy and place it in the blue bowl.",
    "green toy, blue bowl",
    "20 demos",
    "finetune mode full",
    f"~{experiments.PAPER_TASKS['organize_toy'].estimated_steps:,d} steps",
    "801 epochs x the windows of data/organize_toy/organize_toy_demos",
    "frame stride  3 (demos at 60 Hz run at 20 Hz)",
    "3,543,552",
    "5,315,328",
  ):
    assert text in out, text


def test_a_task_name_typo_is_named_with_the_family():
  with pytest.raises(config_lib.UserError, match="did you mean finetune_organize_toy"):
    config_lib.get("finetune:organise_toy")
  with pytest.raises(config_lib.UserError, match="family of experiments"):
    config_lib.get("finetune")
