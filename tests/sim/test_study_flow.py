"""The study's flow arms, without running them: each fine-tunes a flow-head model from its own
flow pre-training, and a study runs them only when it names them."""

from controlvla_jax.sim import report, study as study_lib

TASK = "button-press-topdown-v3"


def test_flow_arms_are_flow_models_from_a_flow_pretraining(tmp_path):
  study = study_lib.StudyConfig(
    out_dir=str(tmp_path),
    eval_tasks=(TASK,),
    demos=(2,),
    seeds=(0,),
    variants=("controlvla", "controlvla_flow", "flow_no_object_branch"),
  )
  for name, branch in (("controlvla_flow", True), ("flow_no_object_branch", False)):
    cfg, _ = study_lib.finetune_config(study, TASK, 2, name, 0)
    assert cfg.model.head == "flow" and cfg.model.object_branch is branch
    assert cfg.finetune.use_pretrained and cfg.finetune.mode == "full"
    assert name in report.LABELS
  assert study_lib.finetune_config(study, TASK, 2, "controlvla", 0)[0].model.head == "diffusion"
  assert study_lib.pretrain_dir(study, "flow") != study_lib.pretrain_dir(study, "diffusion")
  assert study_lib.pretrain_dir(study, "diffusion") == tmp_path / "runs" / "pretrain"


def test_a_study_runs_the_flow_arms_only_when_it_names_them():
  assert not {"controlvla_flow", "flow_no_object_branch"} & set(study_lib.StudyConfig().variants)
  assert {v.head for v in study_lib.VARIANTS.values()} == {"diffusion", "flow"}
