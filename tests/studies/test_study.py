"""The study end to end at the smallest scale: collect, the pilot, pre-train, the prior check,
fine-tune two arms, evaluate through the server (in-domain and perturbed), write one line per
trial and the report; a rerun resumes without redoing. And the study's bookkeeping without
rollouts: cell order, per-arm learning rates, the trial lines, the report's section."""

import dataclasses
import json
import pathlib
import shutil
import socket

import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.commands.study import write_report
from controlvla_jax.errors import UserError
from controlvla_jax.sim import evaluate
from controlvla_jax.studies import (
  cells as cells_lib,
  claims,
  datasets,
  grid,
  priors,
  report,
  rerun,
  runner,
  runs,
  shard_queue,
  significance,
  status as status_lib,
  study_config,
  tables,
  trials,
)

TASK = "button-press-topdown-v3"
HERE = pathlib.Path(__file__).parent


def _small(tmp_path, **kw):
  base = dict(
    out_dir=str(tmp_path / "study"),
    pretrain_config=str(HERE / "tiny_one_layer.py"),  # tiny and tiny_finetune, one layer deep
    finetune_config=str(HERE / "tiny_finetune_one_layer.py"),
    pretrain_tasks=("reach-v3",),
    pretrain_episodes=2,
    eval_tasks=(TASK,),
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
    workers=1,  # collection in this process (tests/sim/test_collect.py covers the workers)
    eval_workers=1,
  )
  return study_config.StudyConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
  """The data of the end-to-end studies below (the same corpus and few-shot set for both:
  `_small`'s, with a pilot on the main task), collected once by the study's own collection."""
  root = tmp_path_factory.mktemp("collected")
  datasets.collect_data(_small(root, pilot_tasks=(TASK,), pilot_steps=(4,), pilot_demos=2))
  return root / "study" / "data"


def _with_data(cfg, collected):
  """`cfg` with `collected` copied into its data folder, where its collection would write it."""
  shutil.copytree(collected, pathlib.Path(cfg.out_dir) / "data")
  return cfg


def _run(cfg):
  """The study as `controlvla study` runs it: the runner, then the report's steps."""
  return write_report(cfg, runner.run(cfg))


@pytest.mark.slow
def test_study_runs_every_stage_and_resumes(tmp_path, collected):
  md = tmp_path / "RESULTS.md"
  md.write_text("# top\n\n<!-- study:study -->\nold\n<!-- /study:study -->\n\ntail\n")
  cfg = _small(
    tmp_path,
    results_dir=str(tmp_path / "results"),
    results_md=str(md),
    pilot_tasks=(TASK,),
    pilot_steps=(2, 4),
    pilot_demos=2,
    pilot_trials=1,
    prior_tasks=("reach-v3",),
    prior_trials=1,
    perturbations=("object_color",),
    publish_priors=True,
    # Through the server; the compute-matched study below evaluates in batched environments,
    # whose warmup also compiles the batch-2 sampler (for 3 evaluations there, not 9 here).
    eval_envs=0,
  )
  _with_data(cfg, collected)  # collected as this study collects it (and does again below)
  before = status_lib.status(cfg)
  assert [(c["state"], c["held_by"], c["evaluations"]) for c in before] == [
    ("pending", None, "0/2"),
    ("pending", None, "0/2"),
  ]
  assert all(c["seconds_left"] is None for c in before)  # nothing measured yet
  path = _run(cfg)
  after = status_lib.status(cfg)
  assert [(c["state"], c["step"], c["seconds_left"]) for c in after] == [("done", 4, None)] * 2
  assert "2 of 2 cells done, 0 left." in status_lib.describe_status(cfg)
  rows = grid.read(tmp_path / "results" / "trials.jsonl")
  stages = [(r["stage"], r["variant"], r["train_steps"], r["perturbation"]) for r in rows]
  assert stages == [
    ("pilot", "dp_scratch", 2, None),
    ("pilot", "dp_scratch", 4, None),
    ("prior", "pretrained", 4, None),
    ("main", "controlvla", 4, None),
    ("main", "controlvla", 4, "object_color"),
    ("main", "dp_scratch", 4, None),
    ("main", "dp_scratch", 4, "object_color"),
  ]
  main = [r for r in rows if r["stage"] == "main"]
  assert {r["layout_seed"] for r in main} == {1_000_000}  # the same layout for every arm
  for key in ("study", "task", "camera", "demos", "variant", "mode", "seed", "trial", "success"):
    assert all(key in r for r in rows), key
  assert main[0]["mode"] == "full" and main[0]["train_s"] > 0
  # The data is recorded with the results, and every trial line names its training set's.
  recorded = json.loads(datasets.data_path(cfg).read_text())
  assert sorted(recorded) == [f"fewshot_{TASK.replace('-v3', '').replace('-', '_')}", "pretrain"]
  fewshot = datasets.task_data(cfg, TASK)
  assert {r["data"] for r in main} == {fewshot} and fewshot is not None
  assert all(r["noise_seed"] == evaluate.noise_seed(r["layout_seed"]) for r in main)  # replayable
  text = path.read_text()
  assert "All 2 cells (task, demos, arm, seed) are done." in text
  assert "ControlVLA (`full` mode)" in text and "Diffusion Policy, scratch" in text
  assert "Pilot" in text and "object_color" in text and (tmp_path / "results/pilot.png").exists()
  assert "--layout <layout_seed>" in text  # how to replay a trial
  top = md.read_text()
  assert "old" not in top and top.endswith("<!-- /study:study -->\n\ntail\n")
  assert "](results/pilot.png)" in top  # links relative to the top-level file
  _run(cfg)  # everything done: nothing is trained or evaluated again
  assert len(grid.read(tmp_path / "results" / "trials.jsonl")) == len(rows)

  # The prior is kept with the results, without the optimizer state, and every pre-trained
  # arm's trial names its fingerprint.
  kept = tmp_path / "results" / "priors" / "diffusion"
  record = json.loads((kept / "prior.json").read_text())
  assert record["step"] == 4 and not (kept / "checkpoints" / "4" / "state").exists()
  import jax

  assert record["versions"]["jax"] == jax.__version__ and record["machine"]["cores"] >= 1
  assert not list(kept.rglob("commit_success.txt"))  # orbax markers name the folder
  assert priors._hash_policy(kept, 4) == record["fingerprint"]
  assert {r["variant"]: r["prior"] for r in rows if r["stage"] != "pilot"} == {
    "pretrained": record["fingerprint"],
    "controlvla": record["fingerprint"],
    "dp_scratch": None,
  }
  # On a machine without the study's runs and data, a cell trains again from the kept prior
  # (nothing is pre-trained again) and its trials come back equal, trial by trial.
  shutil.rmtree(tmp_path / "study")
  result = rerun.rerun(cfg, rerun.parse_cell(cfg, f"{TASK}/2/controlvla/0"))
  assert (result["exact"], result["same"], result["differ"]) == (True, 1, [])
  assert result["prior"] == {
    "committed": [record["fingerprint"]],
    "replayed": record["fingerprint"],
  }
  assert not (tmp_path / "study" / "runs" / "pretrain").exists()
  assert result["data"] == {"committed": [fewshot], "replayed": fewshot}  # collected the same
  assert datasets.check_data(cfg) == []
  assert "1 of 1 trials equal the committed ones" in rerun.describe(result)
  # --retrain deletes the earlier rerun (without it, a finished rerun is only evaluated again).
  marker = tmp_path / "study" / "rerun" / cells_lib.cell_run(cfg, TASK, 2, "controlvla", 0).name
  (marker / "earlier").write_text("")
  again = rerun.rerun(cfg, rerun.parse_cell(cfg, f"{TASK}/2/controlvla/0"), retrain=True)
  assert not (marker / "earlier").exists() and (marker / "checkpoints").exists()
  assert (again["exact"], again["same"]) == (True, 1)
  text = report.write(cfg).read_text()
  assert (
    f"Pre-trained weights: 1 cell and the prior check from the kept diffusion prior "
    f"`{record['fingerprint']}`" in text
  )
  assert text.count(f"| {TASK}/2/controlvla/0 | 1/1 |") == 2  # the reruns' table
  assert f"data {fewshot} -> {fewshot} |" in text
  assert "digest of each of the 4 collected episodes (2 sets" in text
  assert "2 of 2 cells' lines name the fingerprint of their training set (`data`)." in text
  # A study whose pre-training changed does not take the kept prior.
  with pytest.raises(UserError, match="pre-trained with another config.*train.steps"):
    runs.pretrain(dataclasses.replace(cfg, pretrain_steps=5))
  with pytest.raises(UserError, match="not a cell"):
    rerun.parse_cell(cfg, f"{TASK}/3/controlvla/0")
  # A table's cells at once: the done cells a glob matches, in cell order.
  assert rerun.select_done(cfg, (f"{TASK}/2/*/*",)) == [
    (TASK, 2, "controlvla", 0),
    (TASK, 2, "dp_scratch", 0),
  ]
  assert f"--rerun '{TASK}/2/*/*'` trains each of these cells again" in text
  with pytest.raises(UserError, match="--rerun .*/2/\\*/1 matches none of the study's cells"):
    rerun.select_done(cfg, (f"{TASK}/2/*/1",))
  with pytest.raises(UserError, match="not a cell"):
    rerun.select_done(cfg, (f"{TASK}/2/controlvla/7",))


def test_cells_run_seed_by_seed_with_the_other_tasks_arms():
  cfg = study_config.StudyConfig(
    eval_tasks=("a-v3", "b-v3"),
    demos=(10,),
    variants=("controlvla", "dp_scratch", "no_zero_init"),
    secondary_variants=("controlvla", "dp_scratch"),
    seeds=(0, 1),
    scaling_task="a-v3",
    scaling_demos=(5, 10),
    scaling_variants=("controlvla", "dp_scratch"),
  )
  got = cells_lib.cells(cfg)
  assert got[:5] == [
    ("a-v3", 10, "controlvla", 0),
    ("a-v3", 10, "dp_scratch", 0),
    ("a-v3", 10, "no_zero_init", 0),
    ("b-v3", 10, "controlvla", 0),
    ("b-v3", 10, "dp_scratch", 0),
  ]
  assert got[5][3] == 1 and len(got) == 10 + 4  # the 10-demo scaling cells are already there
  assert ("a-v3", 5, "dp_scratch", 1) in got
  # Each pattern of the scaling section's rerun hint selects scaling cells, and together they
  # select all of them: the 5-demo count whole, the scaling arms at the main table's 10.
  patterns = report.scaling_patterns(cfg)
  assert patterns == ["a-v3/5/*/*", "a-v3/10/controlvla/*", "a-v3/10/dp_scratch/*"]
  scaling = {c for c in got if c[0] == "a-v3" and c[2] in cfg.scaling_variants}
  assert set(cells_lib.select(cfg, tuple(patterns))) == scaling


def test_flow_head_arms_come_last():
  cfg = study_config.StudyConfig(
    eval_tasks=("a-v3", "b-v3"),
    demos=(10,),
    variants=("controlvla", "controlvla_flow", "dp_scratch"),
    seeds=(0, 1, 2),
  )
  assert all(c[2] == "controlvla_flow" for c in cells_lib.cells(cfg)[-6:])  # their head last


def _finish(cfg, cell):
  """Writes the trial lines that make `cell` done."""
  rows = []
  for stage, task, demos, variant, seed, perturbation, steps in cells_lib.cell_keys(cfg, cell):
    rows.append(
      dict(stage=stage, task=task, demos=demos, variant=variant, seed=seed, trial=0)
      | dict(perturbation=perturbation, train_steps=steps, success=True)
    )
  grid.append(trials.trials_path(cfg), rows)


def test_the_report_says_how_many_cells_are_done(tmp_path):
  cfg = _small(tmp_path, results_dir=str(tmp_path / "results"), seeds=(0, 1))
  c = cells_lib.cells(cfg)
  assert "**Partial: 0 of 4 cells" in report.progress_line(cfg, [])
  for cell in c[:3]:
    _finish(cfg, cell)
  rows = grid.read(trials.trials_path(cfg))
  assert "**Partial: 3 of 4 cells" in report.progress_line(cfg, rows)
  _finish(cfg, c[3])
  rows = grid.read(trials.trials_path(cfg))
  assert report.progress_line(cfg, rows) == "All 4 cells (task, demos, arm, seed) are done."


def test_shards_take_cells_from_one_queue_and_take_over_a_stopped_shards_cell(tmp_path):
  import subprocess
  import sys
  import threading

  variants = ("dp_scratch", "branch_no_pretrain")  # from scratch: no pre-training to wait for
  cfg = _small(tmp_path, results_dir=str(tmp_path / "results"), variants=variants, seeds=(0, 1))
  c = cells_lib.cells(cfg)
  a = shard_queue.queue(cfg, (0, 2), every_s=0.01)
  b = shard_queue.queue(cfg, (1, 2), every_s=0.01)
  assert next(a)[0] == c[0] and next(b)[0] == c[1]  # each takes the first cell nobody holds
  assert [s["held_by"] for s in status_lib.status(cfg)] == [0, 1, None, None]
  _finish(cfg, c[0])
  assert next(a)[0] == c[2]  # c[1] is b's
  b.close()  # shard 1 stops in the middle of c[1] ...
  _finish(cfg, c[2])
  cell, done = next(a)
  assert cell == c[1] and done == {
    trials.cell_key(r) for r in grid.read(trials.trials_path(cfg))
  }  # ... and shard 0 takes it over
  _finish(cfg, c[1])
  assert next(a)[0] == c[3]
  # With the last cell held, another shard waits for it rather than ending early.
  late = []
  waiter = threading.Thread(target=lambda: late.extend(shard_queue.queue(cfg, (1, 2), 0.01)))
  waiter.start()
  waiter.join(0.3)
  assert waiter.is_alive()
  _finish(cfg, c[3])
  waiter.join(10)
  assert not waiter.is_alive() and late == []
  assert list(a) == [] and all(s["state"] == "done" for s in status_lib.status(cfg))
  # A claim left by a process that was killed holds nothing.
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  path = claims.claim_path(cfg, c[0])
  path.write_text(json.dumps({"shard": 1, "host": socket.gethostname(), "pid": dead.pid}))
  assert claims.holder(cfg, c[0]) is None


def test_scratch_and_pretrained_arms_take_their_own_learning_rate(tmp_path):
  cfg = _small(tmp_path, scratch_lr=1e-3, finetune_lr=3e-4)
  ft = runs.finetune_config(cfg, TASK, 2, "controlvla", 0)[0]
  dp = runs.finetune_config(cfg, TASK, 2, "dp_scratch", 0)[0]
  assert (ft.optim.lr, ft.optim.vision_lr) == (3e-4, 3e-4)
  assert (dp.optim.lr, dp.optim.vision_lr) == (1e-3, 1e-3)
  assert ft.finetune.mode == "full" and ft.model.object_branch and ft.object_names
  assert ft.data.datasets[0].split == "train[:2]" and ft.model.vision.image_size == 32
  matched = runs.finetune_config(cfg, TASK, 2, "dp_scratch_matched", 0)[0]
  assert matched.train.steps == cfg.pretrain_steps + cfg.finetune_steps
  default = runs.finetune_config(_small(tmp_path), TASK, 2, "dp_scratch", 0)[0]
  assert default.optim == config_lib.get("tiny_finetune").optim


def test_the_pilot_checkpoints_every_budget_it_evaluates(tmp_path):
  cfg = _small(tmp_path, pilot_tasks=(TASK,), pilot_steps=(1000, 2500, 4000))
  pc, run = runs.pilot_config(cfg, TASK, 0)
  assert pc.train.steps == 4000 and run.parent.name == "pilot"
  saved = {s for s in range(1, 4001) if s % pc.train.checkpoint_every == 0}
  assert {1000, 2500, 4000} <= saved and pc.train.keep_checkpoints >= len(saved)
  assert not pc.model.object_branch and not pc.finetune.use_pretrained


def test_a_bad_config_is_refused_before_anything_runs(tmp_path):
  from controlvla_jax.errors import UserError

  with pytest.raises(UserError, match="unknown variants"):
    study_config.check(_small(tmp_path, variants=("controlvla", "nope")))
  with pytest.raises(UserError, match="pilot_steps"):
    study_config.check(_small(tmp_path, pilot_tasks=(TASK,)))


def test_the_report_section_is_replaced_only_between_its_markers(tmp_path):
  md = tmp_path / "R.md"
  md.write_text("a\n<!-- study:x -->\nold\n<!-- /study:x -->\nb\n")
  report.replace_section(md, "x", "new\n")
  assert md.read_text() == "a\n<!-- study:x -->\nnew\n<!-- /study:x -->\nb\n"
  with pytest.raises(ValueError, match="study:y"):
    report.replace_section(md, "y", "z")


def test_trial_rows_hold_what_the_analysis_needs(tmp_path):
  from controlvla_jax.sim import evaluate

  cfg = _small(tmp_path)
  res = evaluate.EvalResult(
    TASK,
    "gripperPOV",
    (
      evaluate.TrialResult(5, True, 40, jerk=0.5, seam_jump_mm=3.0, seams=4, time_to_success=40),
      evaluate.TrialResult(6, False, 6),
    ),
  )
  key = ("main", TASK, 2, "branch_only", 1, "table_color", 4)
  rows = trials.trial_rows(cfg, key, res, evaluate.EVAL_SEED_OFFSET, {"train_s": 3.0})
  assert [r["trial"] for r in rows] == [0, 1] and [r["success"] for r in rows] == [True, False]
  assert rows[0]["mode"] == "branch" and rows[0]["perturbation"] == "table_color"
  assert rows[1]["layout_seed"] == evaluate.layout_seed(1, 1)
  assert trials.cell_key(rows[0]) == key
  assert (rows[0]["jerk"], rows[0]["seam_jump_mm"], rows[0]["time_to_success"]) == (0.5, 3.0, 40)
  assert rows[1]["time_to_success"] is None and "jerk_achieved" in rows[1]
  json.dumps(rows)


def test_the_pilot_rules_pick_the_plateau_and_the_tasks_in_range(tmp_path):
  cfg = _small(tmp_path, pilot_tasks=("a-v3", "b-v3", "c-v3"), pilot_steps=(1000, 2000, 3000))
  rates = {  # successes of 20 per (task, budget)
    "a-v3": (4, 10, 11),
    "b-v3": (1, 6, 7),
    "c-v3": (15, 19, 20),
  }
  rows = [
    {"stage": "pilot", "perturbation": None, "task": t, "train_steps": s, "success": i < k}
    for t, ks in rates.items()
    for s, k in zip((1000, 2000, 3000), ks, strict=True)
    for i in range(20)
  ]
  assert tables.pilot_decision(cfg, rows[:-20]) is None  # c-v3 at 3,000 steps is missing
  # pooled: 20/60, 35/60, 38/60: 2,000 steps is within 10 points of the best
  budget, tasks = tables.pilot_decision(cfg, rows)
  assert budget == 2000 and tasks == ["a-v3", "b-v3"]  # c-v3 at 95% is past the ceiling


def test_train_seconds_scale_a_run_whose_first_part_was_stopped(tmp_path):
  run = tmp_path / "run"
  (run / "checkpoints" / "1000").mkdir(parents=True)  # a stopped part left this checkpoint only
  runs.timed(run, 4000, lambda: (run / "checkpoints" / "4000").mkdir())
  record = json.loads((run / "train_seconds.json").read_text())
  assert record["parts"][0]["steps"] == [1000, 4000] and record["total_steps"] == 4000
  record["seconds"] = record["parts"][0]["seconds"] = 300.0  # 3,000 steps measured in 300 s
  (run / "train_seconds.json").write_text(json.dumps(record))
  assert runs.train_seconds(run) == 400.0
  # A record of before step ranges: its seconds as they are.
  (run / "train_seconds.json").write_text(
    json.dumps({"seconds": 12.0, "parts": [{"seconds": 12.0}]})
  )
  assert runs.train_seconds(run) == 12.0
  assert runs.train_seconds(tmp_path / "none") is None


def test_one_shard_pre_trains_each_head_and_a_second_trainer_waits(tmp_path):
  import subprocess
  import sys

  assert [shard_queue.pretrain_owner("diffusion", n) for n in (1, 2, 3)] == [0, 0, 0]
  assert [shard_queue.pretrain_owner("flow", n) for n in (1, 2, 3)] == [0, 1, 1]
  run = tmp_path / "run"
  with claims.exclusive(run):
    # Another process cannot take the lock while this one holds it ...
    probe = (
      "import fcntl, sys; f = open(sys.argv[1], 'w')\n"
      "try:\n  fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB); print('took')\n"
      "except BlockingIOError:\n  print('busy')"
    )
    lock = str(run / ".train.lock")
    assert (
      subprocess.run(
        [sys.executable, "-c", probe, lock], capture_output=True, text=True
      ).stdout.strip()
      == "busy"
    )
  # ... and can once it is released.
  assert (
    subprocess.run(
      [sys.executable, "-c", probe, lock], capture_output=True, text=True
    ).stdout.strip()
    == "took"
  )


def _one_done_one_training(tmp_path):
  """A study of 4 cells: controlvla seed 0 is finished (400 s for its 4 steps, 2 s per trial),
  controlvla seed 1 has a checkpoint at step 1 of 4, dp_scratch seeds 0 and 1 are pending."""
  cfg = _small(tmp_path, results_dir=str(tmp_path / "results"), seeds=(0, 1), trials=3)
  cfg.results.mkdir(parents=True)
  row = {"stage": "main", "task": TASK, "demos": 2, "variant": "controlvla", "seed": 0}
  row |= {"perturbation": None, "train_steps": 4, "train_s": 400.0, "eval_s_per_trial": 2.0}
  (cfg.results / "trials.jsonl").write_text(json.dumps(row) + "\n")
  (cells_lib.cell_run(cfg, TASK, 2, "controlvla", 1) / "checkpoints" / "1").mkdir(parents=True)
  return cfg


def test_status_estimates_the_time_left_from_the_finished_cells(tmp_path):
  cfg = _one_done_one_training(tmp_path)
  by_cell = {c["cell"]: c for c in status_lib.status(cfg)}
  assert by_cell[(TASK, 2, "controlvla", 0)]["state"] == "done"
  partial = by_cell[(TASK, 2, "controlvla", 1)]
  assert (partial["state"], partial["step"]) == ("training", 1)
  assert partial["seconds_left"] == 3 * 100.0 + 3 * 2.0  # 3 steps and 3 trials left
  # dp_scratch has no finished cell of its own: the median per step of any (100 s) stands in.
  assert by_cell[(TASK, 2, "dp_scratch", 0)]["seconds_left"] == 4 * 100.0 + 3 * 2.0
  text = status_lib.describe_status(cfg, shards=2)
  assert "1 of 4 cells done, 3 left." in text and "| training | 1/4 | 0/1 | 5 |" in text
  assert "about 0.3 h of work left: about 0.2 h on 2 shards" in text  # 1,118 s, shared by two
  # --only: the estimate counts the selected cells alone (the dp_scratch cells: 812 s).
  text = status_lib.describe_status(cfg, shards=2, only=("*/*/dp_scratch/*",))
  assert "0 of 2 cells matching */*/dp_scratch/* done, 2 left." in text
  assert "controlvla" not in text and "about 0.2 h of work left: about 0.1 h" in text


def test_status_estimates_from_the_cells_of_the_current_engine_where_there_are_any(tmp_path):
  cfg = _one_done_one_training(tmp_path)
  # dp_scratch seed 0 ran on the current engine (seeds together, batched environments): 10 s
  # per step as its share of an ensemble, 0.5 s per trial; the older cell's rates give way.
  row = {"stage": "main", "task": TASK, "demos": 2, "variant": "dp_scratch", "seed": 0}
  row |= {"perturbation": None, "train_steps": 4, "train_s": 40.0, "eval_s_per_trial": 0.5}
  row |= {"train_seeds": 2, "eval_envs": 2}
  with open(cfg.results / "trials.jsonl", "a") as f:
    f.write(json.dumps(row) + "\n")
  by_cell = {c["cell"]: c for c in status_lib.status(cfg)}
  assert by_cell[(TASK, 2, "controlvla", 1)]["seconds_left"] == 3 * 10.0 + 3 * 0.5
  assert by_cell[(TASK, 2, "dp_scratch", 1)]["seconds_left"] == 4 * 10.0 + 3 * 0.5


def test_a_rerun_names_the_trials_that_differ():
  committed = [
    {"trial": i, "layout_seed": 10 + i, "noise_seed": 7, "success": s, "steps": n}
    for i, (s, n) in enumerate([(True, 40), (False, 185), (True, 60)])
  ]
  rerun_rows = [dict(r) for r in committed]
  rerun_rows[2].update(success=False, steps=185)
  got = rerun.compare(committed, rerun_rows)
  assert (got["exact"], got["same"], got["committed_successes"], got["replayed_successes"]) == (
    True,
    2,
    2,
    1,
  )
  assert got["differ"] == [
    {"trial": 2, "layout_seed": 12, "committed": [True, 60], "replayed": [False, 185]}
  ]
  # Trials whose noise the server drew cannot match exactly: only the counts are compared.
  older = [{**r, "noise_seed": None} for r in committed]
  assert rerun.compare(older, committed)["exact"] is False
  text = rerun.describe(
    {"cell": ["t", 10, "controlvla", 1], **got, "prior": {"committed": ["a"], "replayed": "a"}}
  )
  assert "2 of 3 trials equal" in text and "trial 2 (layout 12)" in text
  with pytest.raises(ValueError, match="layout 99"):
    rerun.compare(committed, [{**committed[0], "layout_seed": 99}])


def test_a_deadline_takes_only_the_cells_that_fit_before_it(tmp_path):
  import time

  cfg = _one_done_one_training(tmp_path)
  # Left: controlvla seed 1 (306 s: it is at step 1), dp_scratch seeds 0 and 1.
  q = shard_queue.queue(cfg, deadline=time.time() + 350, every_s=0.01)
  cell, _ = next(q)
  assert cell == (TASK, 2, "controlvla", 1)  # the first cell in order that fits
  _finish(cfg, cell)
  # dp_scratch needs 4 x 100 s + 3 x 2 s: the shard stops instead of starting it.
  assert next(q, None) is None
  q = shard_queue.queue(cfg, deadline=time.time() + 500, every_s=0.01)
  assert next(q)[0] == (TASK, 2, "dp_scratch", 0)


def test_only_takes_the_cells_its_patterns_match_and_refuses_one_that_matches_none(tmp_path):
  from controlvla_jax.errors import UserError

  cfg = _one_done_one_training(tmp_path)
  q = shard_queue.queue(cfg, every_s=0.01, only=("*/*/dp_scratch/1",))
  cell, _ = next(q)
  assert cell == (TASK, 2, "dp_scratch", 1)  # not controlvla seed 1, first in order
  _finish(cfg, cell)
  assert next(q, None) is None  # the others are left to shards without --only
  both = cells_lib.select(cfg, ("*/*/controlvla/*", f"{TASK}/2/dp_scratch/0"))
  assert both == [
    (TASK, 2, "controlvla", 0),
    (TASK, 2, "dp_scratch", 0),
    (TASK, 2, "controlvla", 1),
  ]
  with pytest.raises(UserError, match="matches none") as err:
    cells_lib.select(cfg, ("*/*/controlvla_flow/*",))
  assert f"{TASK}/2/dp_scratch/1" in str(err.value)  # the hint lists the cells
  with pytest.raises(UserError, match="no done cell matches"):
    rerun.select_done(cfg, ("*/*/dp_scratch/0",))  # a cell of the study, not done


def test_the_rollout_cap_is_two_and_a_half_demos_within_the_episode_limit(tmp_path):
  cfg = study_config.StudyConfig(
    out_dir=str(tmp_path), eval_tasks=("a-v3", "b-v3"), eval_max_steps=0
  )
  data = tmp_path / "data"
  data.mkdir()
  for task, lengths in (("a-v3", [40, 74, 61]), ("b-v3", [147, 269])):
    episodes = [{"task": task, "length": n} for n in lengths]
    name = f"fewshot_{task.removesuffix('-v3')}.collection.json"
    (data / name).write_text(json.dumps({"episodes": episodes}))
  assert datasets.record_demo_lengths(cfg) == {"a-v3": 74, "b-v3": 269}  # what the report reads
  assert datasets.max_steps(cfg, "a-v3") == 185  # ceil(2.5 x 74)
  assert datasets.max_steps(cfg, "b-v3") == datasets.EPISODE_LIMIT == 500  # not 673
  rows = [{"task": "a-v3"}, {"task": "b-v3"}]
  assert report._caps(cfg, rows) == (
    "at most 2.5x the longest episode of the task's few-shot collection and at most "
    "Meta-World's episode limit of 500 (a-v3 185, b-v3 500 (2.5x: 673)) steps"
  )
  assert report._caps(dataclasses.replace(cfg, eval_max_steps=300), rows) == "at most 300 steps"


def test_the_scaling_table_tests_controlvla_against_scratch_at_each_demo_count():
  cfg = study_config.StudyConfig(
    eval_tasks=("a-v3",), scaling_task="a-v3", scaling_demos=(5, 10, 20), seeds=(0, 1), trials=10
  )
  wins = {(5, "controlvla"): (6, 7), (5, "dp_scratch"): (2, 3), (10, "controlvla"): (9, 9)}
  wins |= {(10, "dp_scratch"): (4, 2), (20, "controlvla"): (8, None)}  # 20: one arm, seed 0 only
  rows = []
  for (demos, variant), per_seed in wins.items():
    for seed, k in enumerate(per_seed):
      for trial in range(10 if k is not None else 0):
        rows.append(
          dict(stage="main", task="a-v3", demos=demos, variant=variant, seed=seed, trial=trial)
          | dict(perturbation=None, success=trial < k)
        )
  lines = tables.scaling_table(cfg, rows).splitlines()
  assert len(lines) == 2 + 3
  row5, row10, row20 = (line.split(" | ") for line in lines[2:])
  assert row5[1:3] == ["6, 7; 13/20 = 65% [43%, 82%]", "2, 3; 5/20 = 25% [11%, 47%]"]
  assert row20[1:] == ["8, -; 8/10 = 80% [49%, 94%]", "-, -; -", "-", "-", "- |"]
  # Each demo count's CMH p, and Holm's over the two counts that have both arms.
  p = {
    d: significance.compare([r for r in rows if r["demos"] == d], "a-v3")[0].p_value
    for d in (5, 10)
  }
  holm = significance.holm({"5": p[5], "10": p[10]})
  assert row5[4:] == [significance.p_text(p[5]), significance.p_text(holm["5"]) + " |"]
  assert row10[4:] == [significance.p_text(p[10]), significance.p_text(holm["10"]) + " |"]
  assert row5[3].startswith("+40.0 pp [") and holm["5"] >= p[5]


@pytest.mark.slow
def test_the_compute_matched_arm_keeps_and_evaluates_its_curve(tmp_path, collected):
  cfg = _small(
    tmp_path,
    results_dir=str(tmp_path / "results"),
    variants=("dp_scratch", "dp_scratch_matched"),
    matched_curve_steps=(4,),
    matched_curve_seeds=(0,),
    pretrain_steps=4,  # the matched budget: 4 + B = 8
  )
  _with_data(cfg, collected)
  assert cells_lib.cell_keys(cfg, (TASK, 2, "dp_scratch", 0))[-1][0] == "main"  # no curve
  path = _run(cfg)
  run = cells_lib.cell_run(cfg, TASK, 2, "dp_scratch_matched", 0)
  kept = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
  assert kept == [4, 8]  # written every 4 steps (checkpoint_every, down to the curve step)
  rows = grid.read(tmp_path / "results" / "trials.jsonl")
  got = [(r["stage"], r["variant"], r["train_steps"]) for r in rows]
  assert got == [
    ("main", "dp_scratch", 4),
    ("main", "dp_scratch_matched", 8),
    ("curve", "dp_scratch_matched", 4),
  ]
  curve, final = rows[2], rows[1]
  assert (curve["layout_seed"], curve["noise_seed"]) == (final["layout_seed"], final["noise_seed"])
  assert all(c["state"] == "done" for c in status_lib.status(cfg))
  text = path.read_text()
  assert "### The compute-matched baseline's own curve" in text
  assert "| 8 (final) |" in text and "| Diffusion Policy, scratch at B |" in text
  assert (tmp_path / "results" / "matched_curve.png").exists()


def test_a_cells_seeds_train_as_one_ensemble_of_the_free_seeds_that_stand_where_it_stands(
  tmp_path,
):
  import contextlib

  cfg = _small(
    tmp_path,
    variants=("controlvla", "dp_scratch_matched"),
    seeds=(0, 1, 2, 3),
    matched_curve_steps=(2,),
    matched_curve_seeds=(3,),
  )
  first = (TASK, 2, "controlvla", 0)
  _finish(cfg, (TASK, 2, "controlvla", 2))  # done: not trained again
  done = trials.trials(cfg).done()
  run3 = cells_lib.cell_run(cfg, TASK, 2, "controlvla", 3)
  (run3 / "checkpoints" / "2").mkdir(parents=True)  # stands at another step: trained alone
  with contextlib.ExitStack() as held:
    assert runner.seed_group(cfg, done, first, 0, (), held) == [first, (TASK, 2, "controlvla", 1)]
    # The others' claims stay held until the group is evaluated.
    with claims.claim(cfg, (TASK, 2, "controlvla", 1), 1) as other:
      assert not other
  # A seed another shard holds is left to it; a curve seed keeps other checkpoints.
  with contextlib.ExitStack() as held, claims.claim(cfg, (TASK, 2, "controlvla", 1), 1):
    assert runner.seed_group(cfg, done, first, 0, (), held) == [first]
  matched = (TASK, 2, "dp_scratch_matched", 0)
  with contextlib.ExitStack() as held:
    got = runner.seed_group(cfg, done, matched, 0, (), held)
  assert got == [matched, (TASK, 2, "dp_scratch_matched", 1), (TASK, 2, "dp_scratch_matched", 2)]
  alone = dataclasses.replace(cfg, seeds_together=False)
  with contextlib.ExitStack() as held:
    assert runner.seed_group(alone, done, first, 0, (), held) == [first]
