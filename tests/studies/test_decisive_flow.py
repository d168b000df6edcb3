"""The decisive study's cell end to end at the smallest scale: collect a few-shot set, train a
run with two kept checkpoints, evaluate both on validation layouts, select the tested step from
those lines alone, run the test trials at it in-domain and under a graded condition, write
every line with the fields the issue names; a second run of the cell does nothing again."""

import pytest

from controlvla_jax.sim import evaluate
from controlvla_jax.studies.decisive import corpora, decisions, flow, plan, schema, selection
from controlvla_jax.studies.decisive.decisions import Index, Run
from controlvla_jax.studies.sweep import VALIDATION_LAYOUTS

pytest.importorskip("metaworld")

TASK = "button-press-topdown-v3"
FIELDS = ("study", "stage", "task", "camera", "demos", "variant", "seed", "trial", "success",
          "steps", "perturbation", "prior", "prior_episodes", "lr", "norm", "checkpoint_step",
          "selected_on", "jitter")  # fmt: skip


def tiny(tmp_path, **kw):
  base = dict(
    out_dir=str(tmp_path / "study"),
    results_dir=str(tmp_path / "results"),
    pretrain_config="tiny",
    finetune_config="tiny_finetune",
    settings=(schema.Setting(TASK, 2),),
    variants=("dp_scratch",),
    seeds=(0, 1),
    trials=2,
    validation_trials=2,
    run_steps=4,
    keep_every=2,
    warmup_steps=1,
    batch_size=4,
    eval_max_steps=6,
    image_size=32,
    num_videos=0,
    eval_workers=1,
    workers=1,
    conditions=("object_hue_90",),
  )
  return schema.DecisiveConfig(**{**base, **kw})


@pytest.mark.slow
def test_a_main_cell_tests_at_the_step_its_validation_lines_select(tmp_path):
  study = tiny(tmp_path)
  corpora.collect_all(study)
  run = Run(TASK, 2, "gripperPOV", "dp_scratch", None, 1e-3, "task", False, 1)
  cell = plan.Planned(plan.Cell("main", run), True, (None, "object_hue_90"))
  grid = flow.trials_grid(study)
  flow.run_cell(study, cell, grid)
  rows = grid.rows()
  val = [r for r in rows if r["stage"] == "validation"]
  test = [r for r in rows if r["stage"] == "main"]
  assert sorted({r["checkpoint_step"] for r in val}) == [2, 4] and len(val) == 4
  assert {r["layout_seed"] for r in val} == {
    VALIDATION_LAYOUTS + 10_000,
    VALIDATION_LAYOUTS + 10_001,
  }
  assert {r["layout_seed"] for r in test} == {
    evaluate.EVAL_SEED_OFFSET + 10_000 + i for i in (0, 1)
  }
  curve = Index(study, val).get("validation", run)
  assert {r["checkpoint_step"] for r in test} == {selection.selected_step(curve)}
  assert [r["perturbation"] for r in test] == [None, None, "object_hue_90", "object_hue_90"]
  for r in rows:
    assert all(k in r for k in FIELDS), set(FIELDS) - set(r)
    assert (r["prior"], r["prior_episodes"], r["lr"], r["norm"], r["jitter"]) == (
      None,
      0,
      1e-3,
      "task",
      False,
    )
  assert {r["selected_on"] for r in test} == {"validation"} and {r["selected_on"] for r in val} == {
    None
  }
  assert plan.cell_done(study, cell, Index(study, rows))
  flow.run_cell(study, cell, grid)  # done: nothing is evaluated again
  assert len(grid.rows()) == len(rows)
  # Test lines never choose: more test successes at another step leave the selection as it is.
  other = 6 - selection.selected_step(curve)
  fake = [{**r, "checkpoint_step": other, "success": True} for r in test]
  assert selection.selected_step(Index(study, rows + fake).get("validation", run)) == 6 - other
  assert decisions.kept_steps(study) == [2, 4]
