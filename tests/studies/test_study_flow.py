"""The study's flow arms, without running them: each fine-tunes a flow-head model from its own
flow pre-training, and a study runs them only when it names them."""

from controlvla_jax.studies import runs, study_config, tables, variants

TASK = "button-press-topdown-v3"


def test_flow_arms_are_flow_models_from_a_flow_pretraining(tmp_path):
  study = study_config.StudyConfig(
    out_dir=str(tmp_path),
    eval_tasks=(TASK,),
    demos=(2,),
    seeds=(0,),
    variants=("controlvla", "controlvla_flow", "flow_no_object_branch"),
  )
  for name, branch in (("controlvla_flow", True), ("flow_no_object_branch", False)):
    cfg, _ = runs.finetune_config(study, TASK, 2, name, 0)
    assert cfg.model.head == "flow" and cfg.model.object_branch is branch
    assert cfg.finetune.use_pretrained and cfg.finetune.mode == "full"
    assert name in variants.LABELS
  assert runs.finetune_config(study, TASK, 2, "controlvla", 0)[0].model.head == "diffusion"
  assert runs.pretrain_dir(study, "flow") != runs.pretrain_dir(study, "diffusion")
  assert runs.pretrain_dir(study, "diffusion") == tmp_path / "runs" / "pretrain"


def test_a_study_runs_the_flow_arms_only_when_it_names_them():
  assert not {"controlvla_flow", "flow_no_object_branch"} & set(study_config.StudyConfig().variants)
  assert {v.head for v in variants.VARIANTS.values()} == {"diffusion", "flow"}


def _trials(variant, seed, successes, n=10):
  return [
    {
      "stage": "main",
      "task": TASK,
      "demos": 2,
      "variant": variant,
      "seed": seed,
      "trial": i,
      "success": i < successes,
      "perturbation": None,
    }
    for i in range(n)
  ]


def test_the_flow_heads_own_comparison_waits_for_both_flow_arms():
  rows = _trials("controlvla", 0, 7) + _trials("controlvla_flow", 0, 9)
  assert tables.flow_lines(rows, TASK, 2) == []
  rows += _trials("flow_no_object_branch", 0, 2) + _trials("controlvla_flow", 1, 8)
  text = "\n".join(tables.flow_lines(rows, TASK, 2))
  assert "outside the Holm family" in text
  # Only the seed both flow arms have is compared: 9/10 against 2/10 (seed 1 is unpaired).
  assert "| flow_no_object_branch | 9/10 [" in text and "2/10 [" in text
  assert "controlvla k/n" not in text  # the diffusion arm is not part of it
