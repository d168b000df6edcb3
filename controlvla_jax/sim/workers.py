"""Runs expert episodes in parallel processes, each owning its environments, with a progress bar.

Processes are spawned (never forked: MuJoCo's GL context and TensorFlow do not survive a fork).
Work is dealt round-robin, so every worker takes a share of every task and builds one environment
per task it sees. Workers write finished episodes straight to the staging folder and report
(task, seed, success, length) on a queue; a failure in any worker stops the run with its traceback.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import pathlib
import queue as queue_lib
import traceback
from collections.abc import Callable, Sequence

import tqdm

Item = tuple[str, int]  # (task, layout seed)


def collect_items(
  items: Sequence[Item], settings: dict, stage: pathlib.Path, report: Callable[[tuple], None]
) -> None:
  """Records and stages each (task, seed) in order, reusing one environment per run of a task."""
  from controlvla_jax.sim import appearance, env as env_lib, expert, staging

  for task, group in itertools.groupby(items, key=lambda item: item[0]):
    with env_lib.MetaWorldEnv(
      task,
      camera=settings["camera"],
      image_size=settings["image_size"],
      exterior_camera=settings["exterior_camera"],
      max_steps=settings["max_steps"],
    ) as env:
      for _, seed in group:
        if settings.get("appearance", "canonical") != "canonical":
          env.set_appearance(appearance.episode_appearance(settings, seed, len(env.object_names)))
        demo = expert.run_expert(env, seed, settings["extra_steps"])
        staging.save(staging.episode_path(stage, task, seed), demo)
        report(("done", task, seed, demo.success, demo.length))


def _worker(items, settings, stage, queue) -> None:
  try:
    collect_items(items, settings, stage, queue.put)
  except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
    queue.put(("error", traceback.format_exc()))


def run(items: Sequence[Item], settings: dict, stage: pathlib.Path, workers: int) -> list[tuple]:
  """Collects `items` with `workers` processes (in this process when workers <= 1).

  Returns:
    The ("done", task, seed, success, length) reports, in completion order.
  """
  reports: list[tuple] = []
  if not items:
    return reports
  bar = tqdm.tqdm(total=len(items), desc="expert demos", unit="ep", smoothing=0.1)

  def record(report: tuple) -> None:
    reports.append(report)
    bar.update(1)
    bar.set_postfix(success=f"{sum(r[3] for r in reports)}/{len(reports)}", task=report[1])

  try:
    if workers <= 1:
      collect_items(items, settings, stage, record)
    else:
      _run_processes(items, settings, stage, min(workers, len(items)), record)
  finally:
    bar.close()
  return reports


def _run_processes(items, settings, stage, workers: int, record) -> None:
  shares = [(list(items[k::workers]), settings, stage) for k in range(workers)]
  run_spawned(_worker, shares, len(items), record, "a collection")


def run_spawned(target, shares: Sequence[tuple], reports: int, on_report, what: str) -> None:
  """Runs `target(*share, queue)` in one spawned process per share (MuJoCo's GL context does
  not survive a fork) and hands each of the `reports` reports it puts on the queue to
  `on_report`; a report ("error", traceback, ...) stops every worker and raises with the
  traceback, as does a worker that dies without reporting (`next_report`). `what` names a
  worker in the messages ("a collection")."""
  ctx = mp.get_context("spawn")
  queue = ctx.Queue()
  procs = [ctx.Process(target=target, args=(*share, queue), daemon=True) for share in shares]
  for p in procs:
    p.start()
  try:
    for _ in range(reports):
      report = next_report(queue, procs, what)
      if report[0] == "error":
        raise RuntimeError(f"{what} worker failed:\n{report[1]}")
      on_report(report)
    for p in procs:
      p.join()
  finally:
    for p in procs:
      if p.is_alive():
        p.terminate()


def next_report(queue, procs, what: str = "a collection") -> tuple:
  """The next report on `queue`; raises when a worker died without reporting."""
  while True:
    try:
      return queue.get(timeout=2.0)
    except queue_lib.Empty:
      dead = [p for p in procs if p.exitcode not in (None, 0)]
      if dead:  # killed without reporting (out of memory, a signal)
        raise RuntimeError(f"{what} worker exited with code {dead[0].exitcode}") from None
      if all(p.exitcode is not None for p in procs):
        raise RuntimeError(f"{what} workers exited with work left unreported") from None
