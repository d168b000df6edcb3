"""The study's data: the pre-training corpus and one few-shot set per held-out task, collected
under `<out_dir>/data`, and what the results keep of them: the digest of every episode
(`<results_dir>/data.json`, `check_data`) and the longest demo of each evaluated task
(`<results_dir>/demo_lengths.json`, which sets the rollout cap the report names)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import pathlib

from controlvla_jax.studies.study_config import StudyConfig, fewshot_tasks, slug

# Meta-World's episode limit (`max_path_length`): its environments refuse a step past it.
EPISODE_LIMIT = 500


def collect_data(study: StudyConfig) -> None:
  # sim.collect imports MuJoCo, which must come after TensorFlow (studies/runner.py): not at
  # module level.
  from controlvla_jax.sim import collect

  data = pathlib.Path(study.out_dir) / "data"
  limit = study.collect_max_steps or max(study.eval_max_steps, 200)
  settings = collect.Settings(camera=study.camera, image_size=study.image_size, max_steps=limit)
  sets = [("pretrain", study.pretrain_tasks, study.pretrain_episodes)]
  most = max(
    (
      *study.demos,
      *(study.scaling_demos if study.scaling_task else ()),
      *((study.pilot_demos,) if study.pilot_tasks else ()),
    ),
    default=0,
  )
  sets += [(f"fewshot_{slug(t)}", (t,), most) for t in fewshot_tasks(study)]
  for name, tasks, episodes in sets:
    manifest = data / f"{name}.collection.json"
    have = len(json.loads(manifest.read_text())["episodes"]) if manifest.exists() else 0
    if tasks and have < len(tasks) * episodes:  # a larger set resumes from the staged demos
      collect.collect(
        tasks, episodes, study.collect_seed, str(data), name, settings, workers=study.workers
      )


def collected(study: StudyConfig) -> bool:
  """Whether every set of the study has its manifest (shard 0 is done collecting)."""
  data = pathlib.Path(study.out_dir) / "data"
  names = ["pretrain", *(f"fewshot_{slug(t)}" for t in fewshot_tasks(study))]
  return all((data / f"{name}.collection.json").exists() for name in names)


def data_path(study: StudyConfig) -> pathlib.Path:
  """The committed record of the study's data (`check_data`)."""
  return study.results / "data.json"


def data_digests(study: StudyConfig) -> dict:
  """{dataset: [[task, layout seed, digest], ...]} of every collected set (`set_digests`)."""
  data = pathlib.Path(study.out_dir) / "data"
  return {p.name.split(".")[0]: set_digests(p) for p in sorted(data.glob("*.collection.json"))}


def set_digests(manifest: pathlib.Path) -> list:
  """[[task, layout seed, digest], ...] of one set, from its manifest (an episode collected before
  manifests carried digests is digested from its staged file, and the manifest updated)."""
  from controlvla_jax.sim import staging  # imports MuJoCo (see `collect_data`)

  m = json.loads(manifest.read_text())
  missing = [e for e in m["episodes"] if "digest" not in e]
  for e in missing:
    e["digest"] = staging.digest(
      staging.episode_path(manifest.parent / f"{m['name']}.staging", e["task"], e["seed"])
    )
  if missing:  # atomically: other shards read the manifest (`max_steps`)
    tmp = manifest.with_name(f"{manifest.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(m, indent=2))
    os.replace(tmp, manifest)
  return [[e["task"], e["seed"], e["digest"]] for e in m["episodes"]]


def data_fingerprint(episodes: list) -> str:
  return hashlib.sha256(json.dumps(episodes).encode()).hexdigest()[:16]


def check_data(study: StudyConfig) -> list[str]:
  """Compares the data collected here with the data the committed results were made on
  (`data_path`, written by the first collection): returns (and prints) one line per dataset
  whose episodes differ, naming the first of them. Rendering and physics are deterministic, so
  a difference means another MuJoCo, Meta-World or renderer build, and cells trained on it are
  not replays of the committed ones (the trial lines' `data` says which data each cell saw).
  Records the evaluated tasks' longest demos too (`record_demo_lengths`)."""
  record_demo_lengths(study)
  now = data_digests(study)
  path = data_path(study)
  if not path.exists():
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_data_json(now))
    return []
  before = json.loads(path.read_text())
  problems = []
  for name, episodes in now.items():
    old = {(t, s): d for t, s, d in before.get(name, [])}
    differ = [(t, s) for t, s, d in episodes if (t, s) in old and old[(t, s)] != d]
    if differ:
      first = ", ".join(f"{t} seed {s}" for t, s in differ[:3])
      problems.append(
        f"data {name}: {len(differ)} of {len(episodes)} episodes differ from the committed "
        f"record {path} ({first}{', ...' if len(differ) > 3 else ''})"
      )
  added = {n: e for n, e in now.items() if n not in before}
  if added:  # a study that grew (another task): record the new sets
    path.write_text(_data_json({**before, **added}))
  for line in problems:
    print(f"warning: {line}", flush=True)
  return problems


def _data_json(sets: dict) -> str:
  """`data_path`'s text: one line per episode, so that a diff names the episodes."""
  body = [
    f"{json.dumps(name)}: [\n" + ",\n".join(f" {json.dumps(e)}" for e in eps) + "\n]"
    for name, eps in sets.items()
  ]
  return "{\n" + ",\n".join(body) + "\n}\n"


def task_data(study: StudyConfig, task: str) -> str | None:
  """The fingerprint of the set a cell on `task` trains on (its few-shot set; a pre-training
  task's: the corpus), for the trial lines."""
  name = f"fewshot_{slug(task)}" if task in fewshot_tasks(study) else "pretrain"
  manifest = pathlib.Path(study.out_dir) / "data" / f"{name}.collection.json"
  return data_fingerprint(set_digests(manifest)) if manifest.exists() else None


def longest_demo(study: StudyConfig, task: str) -> int:
  """The longest expert episode of `task`'s few-shot collection (of the corpus, for a pre-training
  task). A failed expert run counts too (the collection keeps it; training drops it): the
  rule the study's trials ran under."""
  manifest = pathlib.Path(study.out_dir) / "data" / f"fewshot_{slug(task)}.collection.json"
  if not manifest.exists():  # a pre-training task (the prior check): its corpus' demos
    manifest = pathlib.Path(study.out_dir) / "data" / "pretrain.collection.json"
  episodes = [e for e in json.loads(manifest.read_text())["episodes"] if e["task"] == task]
  return max(e["length"] for e in episodes)


def cap(study: StudyConfig, longest: int) -> int:
  """The rollout cap of a task whose longest demo is `longest`: `eval_max_steps`, or where it is
  0, 2.5 x the longest demo, at most Meta-World's `EPISODE_LIMIT`."""
  return study.eval_max_steps or min(EPISODE_LIMIT, math.ceil(2.5 * longest))


def max_steps(study: StudyConfig, task: str) -> int:
  """The rollout cap on `task` (`cap`), from its collection."""
  if study.eval_max_steps:
    return study.eval_max_steps
  return cap(study, longest_demo(study, task))


def demo_lengths_path(study: StudyConfig) -> pathlib.Path:
  return study.results / "demo_lengths.json"


def record_demo_lengths(study: StudyConfig) -> dict[str, int]:
  """Writes {task: longest demo} of the tasks the study evaluates (its few-shot tasks and the
  prior check's) to `demo_lengths_path`: the report's rollout caps, without the data."""
  tasks = [*fewshot_tasks(study), *study.prior_tasks]
  lengths = {t: longest_demo(study, t) for t in dict.fromkeys(tasks)}
  demo_lengths_path(study).parent.mkdir(parents=True, exist_ok=True)
  demo_lengths_path(study).write_text(json.dumps(lengths, indent=1) + "\n")
  return lengths
