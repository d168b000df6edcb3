"""Closed-loop evaluation in Meta-World through the real server and the NumPy client.

The policy runs in a `PolicyServer` on 127.0.0.1; each trial is driven by the robot-side
`ActionChunkBroker` (executing actions[offset:offset + count] of every chunk, then re-querying),
exactly as a robot would. Initial states are held out from the demos by seed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import pathlib
from collections.abc import Callable, Sequence

import numpy as np

from controlvla_jax.data import actions as actions_lib
from controlvla_jax.sim import smoothness, workers as workers_lib

EVAL_SEED_OFFSET = 1_000_000  # demo seeds are small; evaluation layouts start here
# Chunk execution in simulation: the env waits for the policy, so no action is skipped for latency
# (offset 0); COUNT actions of each chunk run before the next query (docs/action_targets.md).
OFFSET, COUNT = 0, 8
NOISE_STRIDE = 1000  # noise seeds per trial: query k of a trial draws noise_seed(layout) + k


@dataclasses.dataclass(frozen=True)
class TrialResult:
  seed: int  # the layout seed
  success: bool  # the env's own success flag, at any step of the trial
  steps: int
  video: str | None = None
  noise_seed: int | None = None  # the first query's noise seed; None: the server drew it
  # smoothness of the executed trajectory (sim/smoothness.py; None where it cannot be measured)
  jerk: float | None = None  # commanded xyz, mm per step^3
  jerk_achieved: float | None = None  # reached xyz, mm per step^3
  seam_jump_mm: float | None = None  # mean over chunk switches
  seams: int | None = None
  time_to_success: int | None = None  # control steps; None for a failure


def noise_seed(layout: int) -> int:
  """The sampler noise seed of a trial's first query, from its layout seed (query k adds k), so
  a trial replays exactly: the same layout and the same noise give the same rollout."""
  return (int(layout) * NOISE_STRIDE) % 2**32


@dataclasses.dataclass(frozen=True)
class EvalResult:
  task: str
  camera: str
  trials: tuple[TrialResult, ...]

  @property
  def successes(self) -> int:
    return sum(t.success for t in self.trials)

  @property
  def rate(self) -> float:
    return self.successes / max(len(self.trials), 1)

  @property
  def interval(self) -> tuple[float, float]:
    return wilson_interval(self.successes, len(self.trials))


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
  """95% Wilson score interval of a success rate k / n (sound at 0 and n, unlike the normal one)."""
  if n == 0:
    return 0.0, 1.0
  p = k / n
  centre = (p + z * z / (2 * n)) / (1 + z * z / n)
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
  return max(0.0, centre - half), min(1.0, centre + half)


_BLANK = np.zeros((1, 1, 3), np.uint8)  # the frame of an env that renders no image (replays)


def frame_for_policy(
  obs: dict, image_key: str, action_space: str, instruction: str, with_masks: bool
) -> dict:
  """One env observation -> the per-step frame the broker sends (unnormalized proprio)."""
  frame = {
    "image": obs[image_key] if image_key in obs else _BLANK,
    "proprio": actions_lib.proprio(
      obs["cartesian_position"], obs["gripper_position"], action_space
    ).astype(np.float32),
    "instruction": instruction,
  }
  if with_masks and "object_masks" in obs:  # absent from a frame the broker will not send
    frame["object_masks"] = obs["object_masks"]
  return frame


def to_target(action: np.ndarray, action_space: str) -> np.ndarray:
  """What the broker hands out (an absolute target, see `actions.absolute_targets`) -> the env's
  DROID-style absolute target [7]: xyz, XYZ euler, gripper."""
  if action_space == "droid_7d":
    return np.asarray(action, np.float64)
  return actions_lib.target_to_droid(action)


def run_trial(
  env,
  broker,
  seed: int,
  image_key: str,
  action_space: str,
  with_masks: bool,
  video_path: pathlib.Path | None = None,
  on_step: Callable[[dict, np.ndarray], None] | None = None,
) -> TrialResult:
  """One rollout from layout `seed`; `on_step(obs, action)` sees each step's observation and the
  action taken from it, before the env steps (studies/probes/grasp_failures.py traces trials
  with it).

  Without a video or `on_step`, a step whose frame the broker will not send (its `reads_frame`;
  a broker without one reads every frame) renders nothing: with a query every 8 steps and
  T_o = 2 that is 6 steps in 8, and the frames the policy sees are the same ones either way."""
  full = tuple(env.render)
  sparse = video_path is None and on_step is None and hasattr(broker, "reads_frame")
  frames, success, steps = [], False, 0
  try:
    obs = env.reset(seed)
    broker.reset()
    trace = smoothness.Trace(broker)
    while steps < env.max_steps:
      steps += 1
      if video_path is not None:
        frames.append(
          np.concatenate(
            [obs[k] for k in ("wrist_image_left", "exterior_image_1_left") if k in obs], 1
          )
        )
      frame = frame_for_policy(obs, image_key, action_space, env.instruction, with_masks)
      action = broker.act(frame)
      trace.commanded(action)
      if on_step is not None:
        on_step(obs, action)
      if sparse:  # what the next observation renders
        env.render = full if broker.reads_frame() else ()
      result = env.step_target(to_target(action, action_space))
      obs = result.obs
      trace.achieved(obs)
      if result.success:
        success = True
        break
      if result.truncated:
        break
  finally:
    env.render = full
  if video_path is not None:
    from controlvla_jax.sim import video

    video.write(video_path, frames, fps=20)
  video = str(video_path) if video_path else None
  return TrialResult(seed, success, steps, video, **trace.summary(success))


def layout_seed(seed: int, trial: int, base: int = EVAL_SEED_OFFSET) -> int:
  """The layout of a trial: disjoint per (base, seed) and from the demos' small seeds."""
  return base + seed * 10_000 + trial


def evaluate(
  run_dir: str,
  task: str,
  trials: int,
  *,
  camera: str = "gripperPOV",
  image_size: int | None = None,
  seed: int = 0,
  max_steps: int | None = None,
  video_dir: str | None = None,
  num_videos: int = 2,
  offset: int = OFFSET,
  count: int = COUNT,
  layout_base: int = EVAL_SEED_OFFSET,
  progress: bool = True,
  make_broker: Callable | None = None,
  url: str | None = None,
  step: int | None = None,
  perturbation: str | None = None,
  workers: int = 1,
  seed_noise: bool = True,
  serve_jpeg_quality: int | None = None,
  envs: int = 1,
) -> EvalResult:
  """`trials` rollouts of the run's newest policy (or checkpoint `step`'s) on held-out layouts
  of `task`.

  Only what the policy reads is rendered (its camera; masks for an object branch; the other
  camera for videos), since rendering is most of a trial's cost. `make_broker(client)` builds
  the broker (default: ActionChunkBroker(offset, count); sim/delayed.py injects a delay); `url`
  is a server of the run's policy already running (default: one is started for this call).
  `perturbation` is an appearance change of `sim/perturb.py` (None: the training scene).
  `workers` > 1 runs the trials in that many processes, each with its own environment and
  client of the one server, which batches their requests; trial i has the same layout either
  way. A custom `make_broker` runs in this process only. With `seed_noise` (the default
  broker only) query k of a trial draws noise seed `noise_seed(layout) + k`, so a trial replays
  exactly; without it the server draws the noise. `serve_jpeg_quality` overrides the run's
  `data.serve_jpeg_quality` for the server started here. `envs` > 1 (default broker, no
  `url`, one worker) runs the trials in that many environments of this process, each query
  round answered by one batched policy call (sim/parallel.py).
  """
  from tqdm import tqdm

  from controlvla_jax.training import checkpoints

  run_cfg, _ = checkpoints.read_run_config(run_dir)
  spec = {
    "task": task,
    "camera": camera,
    "size": image_size or run_cfg.model.vision.image_size,
    "max_steps": max_steps,
    "image_key": run_cfg.data.image_key,
    "action_space": run_cfg.data.action_space,
    "policy_render": (run_cfg.data.image_key,)
    + (("object_masks",) if run_cfg.model.object_branch else ()),
    "perturbation": perturbation,
    "seed": seed,
    "layout_base": layout_base,
    "offset": offset,
    "count": count,
    "video_dir": video_dir,
    "num_videos": num_videos,
    "seed_noise": seed_noise and make_broker is None,
  }
  workers = max(1, min(workers, trials)) if make_broker is None else 1
  if envs > 1 and make_broker is None and url is None and workers == 1:
    return _evaluate_parallel(run_dir, spec, trials, envs, step, serve_jpeg_quality, progress)
  # The default broker sends no prefix: its server compiles no prefix mode.
  modes = None if make_broker else ()
  serving = (
    contextlib.nullcontext(url) if url else ServedRun(run_dir, step, serve_jpeg_quality, modes)
  )
  results: dict[int, TrialResult] = {}
  with serving as url, tqdm(total=trials, desc=f"eval {task}", disable=not progress) as bar:

    def record(i: int, result: TrialResult) -> None:
      results[i] = result
      bar.update(1)
      bar.set_postfix(success=f"{sum(r.success for r in results.values())}/{len(results)}")

    if workers == 1:
      run_trials(spec, list(range(trials)), url, record, make_broker)
    else:
      _run_trial_processes(spec, trials, url, workers, record)
  return EvalResult(task, camera, tuple(results[i] for i in range(trials)))


def _evaluate_parallel(run_dir, spec, trials, envs, step, jpeg_quality, progress) -> EvalResult:
  from tqdm import tqdm

  from controlvla_jax.serving import policy as serving_policy
  from controlvla_jax.sim import parallel

  policy, task = serving_policy.from_run(
    run_dir, step=step, batch_sizes=parallel.batch_sizes(envs), jpeg_quality=jpeg_quality
  )
  policy.warmup(task, prefix_modes=())  # the default broker sends no prefix
  results: dict[int, TrialResult] = {}
  with tqdm(total=trials, desc=f"eval {spec['task']} x{envs}", disable=not progress) as bar:

    def record(i: int, result: TrialResult) -> None:
      results[i] = result
      bar.update(1)

    parallel.run(spec, trials, envs, policy, record, run_trials_with)
  return EvalResult(spec["task"], spec["camera"], tuple(results[i] for i in range(trials)))


def run_trials(
  spec: dict, indices: list[int], url: str, record: Callable, make_broker: Callable | None = None
) -> None:
  """Trials `indices` of one evaluation (`spec`, see `evaluate`) in this process, against the
  policy server at `url`; `record(i, TrialResult)` after each."""
  from controlvla_client import PolicyClient

  run_trials_with(spec, indices, PolicyClient(url, timeout=120.0), record, make_broker)


def run_trials_with(
  spec: dict, indices: list[int], client, record: Callable, make_broker: Callable | None = None
) -> None:
  """`run_trials` through `client` (a PolicyClient, or anything with its `metadata`, `infer`
  and `close`: sim/parallel.py's lockstep slot); the client is closed at the end."""
  from controlvla_client import ActionChunkBroker
  from controlvla_jax.sim.env import MetaWorldEnv

  policy_render = tuple(spec["policy_render"])
  video_render = tuple(dict.fromkeys(("wrist_image_left", "exterior_image_1_left") + policy_render))
  with MetaWorldEnv(
    spec["task"],
    camera=spec["camera"],
    image_size=spec["size"],
    max_steps=spec["max_steps"],
    render=video_render,
    perturbation=spec["perturbation"],
  ) as env:
    if env.mask_image_key != spec["image_key"]:
      raise ValueError(
        f"the run was trained on {spec['image_key']!r} but camera {spec['camera']!r} "
        f"fills {env.mask_image_key!r}: pass the run's camera"
      )
    with_masks = bool(client.metadata["uses_object_branch"])
    broker = (
      make_broker(client)
      if make_broker
      else ActionChunkBroker(client, offset=spec["offset"], count=spec["count"])
    )
    try:
      for i in indices:
        video = (
          pathlib.Path(spec["video_dir"]) / f"{spec['task']}_trial{i:03d}.webm"
          if spec["video_dir"] and i < spec["num_videos"]
          else None
        )
        env.render = video_render if video else policy_render
        layout = layout_seed(spec["seed"], i, spec["layout_base"])
        noise = None
        if spec.get("seed_noise"):  # a custom broker keeps its own seeds
          noise = broker.seed = noise_seed(layout)
        result = run_trial(
          env, broker, layout, spec["image_key"], spec["action_space"], with_masks, video
        )
        record(i, dataclasses.replace(result, noise_seed=noise))
    finally:
      client.close()


def _trial_worker(spec: dict, indices: list[int], url: str, queue) -> None:
  import traceback

  try:
    run_trials(spec, indices, url, lambda i, r: queue.put(("done", i, r)))
  except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
    queue.put(("error", traceback.format_exc(), None))


def _run_trial_processes(spec: dict, trials: int, url: str, workers: int, record) -> None:
  """Trials dealt round-robin to `workers` spawned processes (sim/workers.py `run_spawned`); a
  failure in any of them stops the evaluation with its traceback."""
  shares = [(spec, list(range(k, trials, workers)), url) for k in range(workers)]
  on_report = lambda report: record(report[1], report[2])
  workers_lib.run_spawned(_trial_worker, shares, trials, on_report, "an evaluation")


class ServedRun:
  """Context manager: the run's policy served on a free loopback port; yields its URL.
  `jpeg_quality` overrides the run's `data.serve_jpeg_quality` (None keeps it); `prefix_modes`
  are the prefix modes compiled before it serves (`ServingPolicy.warmup`; None: all)."""

  def __init__(
    self,
    run_dir: str,
    step: int | None = None,
    jpeg_quality: int | None = None,
    prefix_modes: Sequence[str] | None = None,
  ):
    self.run_dir, self.step, self.jpeg_quality = run_dir, step, jpeg_quality
    self.prefix_modes = prefix_modes

  def __enter__(self) -> str:
    from controlvla_jax.serving import policy as serving_policy, server as server_lib

    policy, task = serving_policy.from_run(
      self.run_dir, step=self.step, jpeg_quality=self.jpeg_quality
    )
    policy.warmup(task, self.prefix_modes)
    config = server_lib.ServerConfig(host="127.0.0.1", port=0)
    self.thread = server_lib.ServerThread(server_lib.PolicyServer(policy, config))
    return self.thread.url

  def __exit__(self, *exc) -> None:
    self.thread.stop()


def summarize(results: Sequence[EvalResult]) -> str:
  lines = ["| task | camera | success | 95% interval |", "| --- | --- | --- | --- |"]
  for r in results:
    lo, hi = r.interval
    lines.append(
      f"| {r.task} | {r.camera} | {r.successes}/{len(r.trials)} ({r.rate:.0%}) "
      f"| [{lo:.0%}, {hi:.0%}] |"
    )
  return "\n".join(lines)
