"""The decisive study's data gate, on fake episodes (no MuJoCo rollouts, no TFDS writing): shard
0 collects the sets in the order the cells need them (the canonical few-shot sets, then the
corpora smallest first, each written and checked as soon as its episodes are staged, then the
check tasks' sets), the smaller sets made of the largest corpus' staged episodes; and a decided
cell is ready (and `--status` says so) only once its set is collected."""

import json
import os

import numpy as np
import pytest

from controlvla_jax.studies.decisive import corpora, plan, schema, status

BIG, SMALL = ("reach-v3", "push-v3"), ("reach-v3",)
MAIN, SECOND, CHECK = "button-press-topdown-v3", "door-lock-v3", "push-v3"


def tiny(tmp_path):
  return schema.DecisiveConfig(
    out_dir=str(tmp_path / "study"),
    results_dir=str(tmp_path / "results"),
    priors=(schema.Prior("big", BIG, 3), schema.Prior("small", SMALL, 2)),
    prior_check_tasks=(CHECK,),
    settings=(schema.Setting(MAIN, 2), schema.Setting(SECOND, 1)),
    active_settings=2,
    variants=("controlvla", "dp_scratch"),
    cameras=("gripperPOV", "corner2"),
    workers=1,
    run_steps=4,
    keep_every=2,
  )


def test_shard_0_collects_the_few_shot_sets_first_then_the_corpora_smallest_first(
  tmp_path, monkeypatch
):
  pytest.importorskip("metaworld")
  from controlvla_jax.data import writer
  from controlvla_jax.sim import expert, staging, workers

  events = []

  def stage(items, settings, folder, report):  # an episode's arrays, without a rollout
    for task, seed in items:
      events.append(("staged", folder.name, task, seed))
      a = np.full((1, 7), seed, np.float64)
      demo = expert.Demo(task, seed, True, {"joint_position": a}, a, a[:, :4], np.zeros(1))
      staging.save(staging.episode_path(folder, task, seed), demo)
      report(("done", task, seed, True, 1))

  check = corpora.check_corpus
  monkeypatch.setattr(workers, "collect_items", stage)
  monkeypatch.setattr(
    writer, "write_dataset", lambda e, d, name, **_: events.append(("written", name))
  )
  monkeypatch.setattr(
    corpora, "check_corpus", lambda m: (events.append(("checked", m.name)), check(m))
  )
  study = tiny(tmp_path)
  corpora.collect_all(study)

  def own(name, task, n):  # a set staged in its own folder and written
    return [*(("staged", f"{name}.staging", task, s) for s in range(n)), ("written", name)]

  pool = lambda task, seeds: [("staged", "corpus_2x3.staging", task, s) for s in seeds]
  checked = lambda name: [("written", name), ("checked", f"{name}.collection.json")]
  assert events == [
    *own("fewshot_button_press_topdown", MAIN, 2),
    *own("fewshot_door_lock", SECOND, 1),
    *own("fewshot_button_press_topdown_corner2", MAIN, 2),
    *own("fewshot_door_lock_corner2", SECOND, 1),
    *pool("reach-v3", (0, 1)),  # the small corpus' episodes, staged in the largest's folder
    *checked("corpus_1x2"),  # written (and checked) before the big corpus' extra episodes
    *pool("reach-v3", (2,)),
    *pool("push-v3", (0, 1, 2)),
    *checked("corpus_2x3"),
    *checked("fewshot_push"),  # the check task's set: the big corpus' episodes
  ]
  root = corpora.data_dir(study)
  for name, task, seed in [("corpus_1x2", "reach-v3", 1), ("fewshot_push", CHECK, 2)]:
    linked = staging.episode_path(root / f"{name}.staging", task, seed)
    assert os.path.samefile(linked, staging.episode_path(root / "corpus_2x3.staging", task, seed))
  small, big = (
    json.loads((root / f"{n}.collection.json").read_text()) for n in ("corpus_1x2", "corpus_2x3")
  )
  assert small["episodes"] == big["episodes"][:2]  # the same episodes, digests and draws
  events.clear()
  corpora.collect_all(study)  # resumed with every set there: only the checks run again
  assert events == [
    ("checked", f"{n}.collection.json") for n in ("corpus_1x2", "corpus_2x3", "fewshot_push")
  ]


def test_a_decided_cell_is_ready_only_once_its_set_is_collected(tmp_path):
  study = tiny(tmp_path)
  decided = [p for p in plan.plan(study, []) if p.ready]
  names = lambda cells: {plan.cell_name(p.cell) for p in cells}
  assert {plan.cell_name(p.cell).split("/")[0] for p in decided} == {
    "prior",
    "prior_check",
    "selection",
  }
  states = lambda: {c["cell"]: c["state"] for c in status.status(study)}
  assert {states()[n] for n in names(decided)} == {"waiting for data"}
  assert not any(plan.ready(study, p) for p in decided)
  root = corpora.data_dir(study)
  root.mkdir(parents=True)
  for name in ("fewshot_button_press_topdown", "corpus_1x2"):
    (root / f"{name}.collection.json").write_text(json.dumps({"episodes": []}))
  ready = [p for p in decided if plan.ready(study, p)]
  assert names(ready) == {
    "prior/small",
    *(
      f"selection/{MAIN}/2/gripperPOV/dp_scratch/scratch/lr{lr}/task/plain/s0"
      for lr in ("0.0003", "0.001")
    ),
  }
  now = states()
  assert {now[n] for n in names(ready)} == {"pending"}
  assert {now[n] for n in names(decided) - names(ready)} == {"waiting for data"}
  assert "waiting for data shard 0 has not collected yet" in status.describe_status(study, 2)
