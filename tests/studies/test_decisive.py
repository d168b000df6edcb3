"""The decisive study's rules and bookkeeping without rollouts: the tested-step rule, the
plateau check, the (lr, norm) choice, the headroom and prior checks, the plan they decide (a
spare setting, the chosen point, cells waiting on a prior), the run configs, the corpus check
against the graded test conditions, the status estimate and the report on an empty and on a
filled trials file."""

import json
import random

import numpy as np
import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.errors import UserError
from controlvla_jax.studies.decisive import (
  corpora,
  decisions,
  plan,
  report,
  runs,
  schema,
  selection,
  status,
)
from controlvla_jax.studies.decisive.decisions import Index, Run

TASKS = ("reach-v3", "push-v3")
MAIN, SECOND, SPARE = "button-press-topdown-v3", "door-lock-v3", "door-unlock-v3"


def tiny(tmp_path, **kw):
  base = dict(
    out_dir=str(tmp_path / "study"),
    results_dir=str(tmp_path / "results"),
    priors=(schema.Prior("big", TASKS, 4), schema.Prior("small", TASKS[:1], 2)),
    prior_check_tasks=("reach-v3",),
    prior_check_trials=2,
    prior_check_wins=1,
    settings=(schema.Setting(MAIN, 2), schema.Setting(SECOND, 2)),
    spare_settings=(schema.Setting(SPARE, 2),),
    active_settings=2,
    variants=("controlvla", "no_object_branch", "branch_no_pretrain", "dp_scratch"),
    seeds=(0, 1),
    trials=3,
    validation_trials=2,
    run_steps=4,
    keep_every=2,
    conditions=("object_hue_90",),
    questions=(schema.Question("pre", "Pre?", (("controlvla", "branch_no_pretrain"),)),),
  )
  return schema.DecisiveConfig(**{**base, **kw})


def lines(study, stage, run, step, k, n, perturbation=None):
  return [
    dict(stage=stage, task=run.task, demos=run.demos, camera=run.camera, variant=run.variant,
         prior_name=run.prior, lr=run.lr, norm=run.norm, jitter=run.jitter, seed=run.seed,
         perturbation=perturbation, checkpoint_step=step, trial=i, success=i < k,
         train_steps=study.run_steps, train_s=40.0, eval_s_per_trial=2.0, prior_episodes=0)
    for i in range(n)
  ]  # fmt: skip


def fill(study, rows, successes):
  """Lines for every ready cell that is not done, as the flow writes them, until none is left:
  `successes(cell, step)` gives a checkpoint's validation successes."""
  rng = random.Random(0)
  for _ in range(10):
    index = Index(study, rows)
    todo = [p for p in plan.plan(study, rows) if p.ready and not plan.cell_done(study, p, index)]
    if not todo:
      return
    for p in todo:
      c = p.cell
      if c.stage == "prior":
        prior = runs.prior_of(study, c.prior)
        for t in study.prior_check_tasks:
          k = 2 if prior.name == "big" else 0
          rows += lines(study, "prior_check", decisions.prior_run(prior, t), 9, k, 2)
        continue
      stage = plan.curve_stage(study, c)
      have = Index(study, rows).get(stage, c.run)
      n = study.prior_check_trials if c.stage == "prior_check" else study.validation_trials
      for s in decisions.kept_steps(study):
        if s not in have:
          rows += lines(study, stage, c.run, s, successes(c, s), n)
      if c.stage == "main":
        step = selection.selected_step(Index(study, rows).get(stage, c.run))
        for cond in p.conditions:
          rows += lines(study, "main", c.run, step, rng.randint(0, 3), 3, cond)
  raise AssertionError("the plan did not settle")


def test_the_tested_step_is_the_earliest_within_a_half_width_of_the_best():
  # Best 16/20 = 80% (Wilson [58%, 92%], half-width 16.8 points): 13/20 = 65% is within it,
  # 12/20 = 60% is not.
  assert selection.selected_step({1000: (5, 20), 2000: (13, 20), 3000: (16, 20)}) == 2000
  assert selection.selected_step({1000: (5, 20), 2000: (12, 20), 3000: (16, 20)}) == 3000
  assert selection.half_width((16, 20)) == pytest.approx(0.168, abs=0.001)
  assert selection.plateaued({1: (2, 20), 2: (16, 20), 3: (14, 20), 4: (15, 20)}, 3, 0.15)
  assert not selection.plateaued({1: (16, 20), 2: (14, 20), 3: (10, 20), 4: (8, 20)}, 3, 0.15)


def test_the_grid_point_is_the_best_at_its_selected_step_then_the_first():
  flat = {1: (10, 20), 2: (10, 20)}
  assert selection.choose({(3e-4, "prior"): flat, (1e-3, "prior"): {1: (5, 20), 2: (12, 20)}}) == (
    1e-3,
    "prior",
  )
  assert selection.choose({(3e-4, "prior"): flat, (3e-4, "task"): flat}) == (3e-4, "prior")
  # Equal at the selected step: the higher best wins.
  assert selection.choose(
    {(3e-4, "task"): {1: (10, 20)}, (1e-3, "task"): {1: (10, 20), 2: (12, 20)}}
  ) == (1e-3, "task")
  assert selection.prior_wins({"a": (3, 4), "b": (1, 4)}, {"a": {1: (2, 4)}, "b": {1: (1, 4)}}) == [
    "a"
  ]
  assert selection.has_headroom([0.65, 0.5], 0.7) and not selection.has_headroom([0.7], 0.7)


def test_the_plan_takes_a_spare_for_a_setting_without_headroom_and_the_chosen_points(tmp_path):
  study = tiny(tmp_path)
  first = plan.plan(study, [])
  ready = {plan.cell_name(p.cell) for p in first if p.ready}
  # Before any line: the priors, their checks and the scratch arms' selection on the settings;
  # the pre-trained arms wait for the prior check, the main cells for their points.
  assert {n.split("/")[0] for n in ready} == {"prior", "prior_check", "selection"}
  assert not any("p" in n.split("/")[5] and n.startswith("selection") for n in ready if "@" in n)
  assert all(p.cell.run.prior is None for p in first if p.ready and p.cell.stage == "selection")
  assert not any(SPARE in plan.cell_name(p.cell) for p in first)

  # The main setting's scratch arm reaches 2/2 at lr 1e-3 only: no headroom there.
  def successes(cell, step):
    r = cell.run
    return 2 if r.task == MAIN and r.variant == "dp_scratch" and r.lr == 1e-3 else 1

  rows = []
  fill(study, rows, successes)
  index = Index(study, rows)
  s = decisions.settings(index)
  assert [x.task for x in s.candidates] == [MAIN, SECOND, SPARE]
  assert [x.task for x, _ in s.active] == [SECOND, SPARE] and s.main.task == SECOND
  assert decisions.largest(index, "gripperPOV") == (runs.prior_of(study, "big"), True)
  assert decisions.usable(index, runs.prior_of(study, "small")) is False  # 0 of 2 on its task
  main_cells = [p.cell.run for p in plan.plan(study, rows) if p.cell.stage == "main"]
  assert {(r.task, r.prior) for r in main_cells if r.variant == "controlvla"} == {
    (SECOND, "big"),
    (SPARE, "big"),
  }  # the small prior failed its check: no dose arm from it
  for r in main_cells:  # every main cell at its arm's chosen point
    group = r._replace(lr=None, norm=None, jitter=False, seed=0)
    assert (r.lr, r.norm) == decisions.chosen(index, group)
  assert {r.jitter for r in main_cells if r.task == SECOND} == {False, True}
  assert {r.jitter for r in main_cells if r.task == SPARE} == {False}
  assert all(plan.cell_done(study, p, index) for p in plan.plan(study, rows))
  text = report.markdown(study, rows)
  assert "| big (gripperPOV) | 8 | 2/2 vs 1/2 | 1 | yes |" in text
  assert "| small (gripperPOV) | 2 | 0/2 vs 1/2 | 0 | **no** |" in text
  assert f"| {MAIN}, 2 demos | 2/2 = 100% [34%, 100%] (lr 0.001) | **no** |" in text
  assert f"| {SECOND} 2 | in-domain | controlvla | branch_no_pretrain |" in text
  assert "Reproduce: `controlvla study --config study --report`" in text
  assert "| controlvla+jitter | " in text  # the retention table


def test_every_line_of_a_run_with_headroom_above_the_ceiling_moves_on(tmp_path):
  study = tiny(tmp_path, headroom=0.4)  # 1/2 = 50% is above it everywhere: no setting has headroom
  rows = []
  fill(study, rows, lambda cell, step: 1)
  s = decisions.settings(Index(study, rows))
  assert s.active == [] and s.main is None
  assert "(not run yet" in report.markdown(study, rows)


def test_the_runs_take_their_point_a_constant_lr_kept_checkpoints_and_colour_jitter_alone(tmp_path):
  study = tiny(
    tmp_path,
    finetune_config="tiny_finetune",
    pretrain_config="tiny",
    run_steps=8000,
    keep_every=1000,
  )
  run = Run(MAIN, 2, "gripperPOV", "controlvla", "big", 1e-3, "task", True, 1)
  cfg, path = runs.finetune_config(study, run)
  assert cfg.optim.lr == cfg.optim.vision_lr == 1e-3 and cfg.optim.schedule == "constant"
  assert (cfg.train.steps, cfg.train.keep_period, cfg.train.checkpoint_every) == (8000, 1000, 1000)
  assert cfg.finetune.reuse_norm_stats is False and cfg.data.augment
  assert (cfg.data.crop_scale, cfg.data.rotation_deg, cfg.data.color_jitter) == (
    1.0,
    0.0,
    (0.3, 0.4, 0.5, 0.08),
  )
  assert cfg.data.datasets[0].name == "fewshot_button_press_topdown" and path.name.endswith("_s1")
  plain, _ = runs.finetune_config(study, run._replace(norm="prior", jitter=False, lr=3e-4))
  assert plain.finetune.reuse_norm_stats and not plain.data.augment and plain.optim.lr == 3e-4
  other = runs.finetune_config(study, run._replace(camera="corner2"))[0]
  assert other.data.datasets[0].name == "fewshot_button_press_topdown_corner2"
  assert other.data.image_key == "exterior_image_1_left"
  pre = runs.prior_config(study, runs.prior_of(study, "big"))
  assert (pre.data.datasets[0].name, pre.train.steps, pre.data.crop_scale) == (
    "corpus_2x4",
    3000,
    1.0,
  )  # 15,000 x sqrt(8 / 240)


def test_pretraining_steps_grow_with_the_square_root_of_the_corpus(tmp_path):
  dc = config_lib.load("sim_decisive")
  steps = {p.name: schema.pretrain_steps_for(dc, p) for p in dc.priors}
  assert steps == {
    "p2250s0": 46000,
    "p2250s1": 46000,
    "p2250s0c2": 46000,
    "p900": 29000,
    "p240": 15000,
  }
  assert [p.size for p in dc.priors] == [2250, 2250, 2250, 900, 240]
  schema.check(dc)
  with pytest.raises(UserError, match="multiple of keep_every"):
    schema.check(tiny(tmp_path, run_steps=5))
  with pytest.raises(UserError, match="arm 'controlvla@nope'"):
    schema.check(
      tiny(tmp_path, questions=(schema.Question("q", "?", (("controlvla@nope", "dp_scratch"),)),))
    )


def test_a_corpus_that_holds_a_test_condition_is_refused(tmp_path):
  from controlvla_jax.sim import appearance

  def manifest(looks, mode="random"):
    path = tmp_path / f"m{len(looks)}{mode}.json"
    eps = [{"task": "reach-v3", "seed": i, "appearance": a.to_json()} for i, a in enumerate(looks)]
    path.write_text(json.dumps({"settings": {"appearance": mode}, "episodes": eps}))
    return path

  rng = np.random.default_rng(0)
  draws = [appearance.episode_appearance({"appearance": "random"}, s, 3) for s in range(300)]
  draws += [appearance.draw(rng, 2) for _ in range(300)]
  corpora.check_corpus(manifest(draws))  # every random draw keeps out of the conditions
  assert all(appearance.conflicts(d) == [] for d in draws)
  for name in appearance.CONDITIONS:
    assert appearance.conflicts(appearance.condition(name, 3)), name
    with pytest.raises(UserError, match="holds a test condition"):
      corpora.check_corpus(manifest([*draws[:3], appearance.condition(name, 3)]))
  with pytest.raises(UserError, match="without randomized appearance"):
    corpora.check_corpus(manifest(draws[:2], "canonical"))


def test_status_estimates_the_time_left_from_the_measured_rates(tmp_path):
  study = tiny(tmp_path)
  before = status.describe_status(study, 2)
  assert "0 of" in before and "h of process time left" not in before  # nothing measured yet
  rows = []
  fill(study, rows, lambda cell, step: 1)
  done = rows[: len(rows) // 2]
  path = tmp_path / "results" / "trials.jsonl"
  path.parent.mkdir(parents=True)
  path.write_text("".join(json.dumps(r) + "\n" for r in done))
  cells = status.status(study)
  left = [c for c in cells if c["state"] != "done"]
  assert left and all(c["seconds_left"] is not None for c in left)
  # A pending main cell: 4 steps at 40 s / 4 steps, 2 validation evaluations of 2 trials and
  # its test evaluations of 3 trials, at 2 s per trial.
  pending = next(
    c for c in left if c["cell"].startswith("main") and c["evaluations"].startswith("0/")
  )
  n_tests = int(pending["evaluations"].split("/")[1]) - 2
  assert pending["seconds_left"] == pytest.approx(4 * 10.0 + 2 * 2 * 2.0 + n_tests * 3 * 2.0)
  assert "h of process time left" in status.describe_status(study, 2)


def test_the_committed_section_is_the_report_of_the_committed_trials(monkeypatch):
  import pathlib
  import re

  from controlvla_jax.studies.trials import read_trials

  root = pathlib.Path(__file__).resolve().parents[2]
  monkeypatch.chdir(root)
  cfg = config_lib.load("sim_decisive")
  md = report.markdown(cfg, read_trials(cfg), "docs/results/sim_decisive/")
  text = (root / cfg.results_md).read_text()
  section = re.search(r"<!-- study:sim_decisive -->\n(.*?)<!-- /study:sim_decisive -->", text, re.S)
  assert md == section.group(1)
