"""The simulation policy's figures (`controlvla bench --only sim`): the policy the study trains.

  train    the study's fine-tuning step (`mc.sim()` with the object branch, every parameter
           training, as `full` mode does) at batch 32 (the study's) and 64, through the trainer's
           own jitted step; FLOPs counted from the shapes (flops.sim_policy_train) beside the
           lowered StableHLO's dots (convolutions not parsed) and XLA's cost analysis
  chunk    one batch-1 `sample_actions` (both frames' encoders, the object tokens, then every
           step) for the diffusion head (DDIM-16) and the flow head (Euler-10), against the
           weight bytes the chunk must read (every decoder weight once per step) at the read
           bandwidth and its FLOPs at the matmul rate
  env      one environment step of the study's main task as a trial takes it: physics alone,
           and physics + the wrist frame + the object masks (what a step that feeds the policy
           renders); seconds per trial from those and the chunk, for a trial that runs to the
           study's 200-step limit with a query every 8 steps and 2 rendered frames in 8

Every row's name contains "sim", so `--json F` holds them under "sim".
"""

from __future__ import annotations

import time

import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.bench import flops, sampling, tasks, timing, training
from controlvla_jax.models import config as mc, policy as policy_lib

BATCHES = (32, 64)  # the study's batch, and the batch the independent CNN peer was timed at
TASK = "bin-picking-v3"  # the study's main task
TRIAL_STEPS, QUERY_EVERY, FRAMES_READ = 200, 8, 2  # the study's limit; broker count; T_o


def policy_config(head: str = "diffusion") -> mc.PolicyConfig:
  """The study's cell policy: two objects (the main task's), the object branch on."""
  return mc.sim(object_branch=True, head=head)


def train(batch: int, repeats: int) -> dict:
  cfg = policy_config()
  out = training.measure(
    f"sim policy (batch {batch})",
    lambda: tasks.policy_train_task(cfg, batch),
    flops.sim_policy_train(cfg, batch),
    batch,
    repeats,
  )
  return {**out, "memory_tokens": cfg.memory_length}


def weight_bytes(cfg: mc.PolicyConfig, steps: int) -> int:
  """f32 bytes a chunk reads at least: every weight once, the decoder's step weights (all but
  the K/V projections of the cached memories) once more per further step."""
  abstract = nnx.state(nnx_utils.abstract(policy_lib.factory(cfg)), nnx.Param)
  total = sum(int(np.prod(v.shape)) * 4 for _, v in nnx.to_flat_state(abstract))
  return total + (steps - 1) * sampling.step_weight_bytes(cfg)


def chunk(head: str, repeats: int, bandwidth_gbs: float) -> dict:
  cfg = policy_config(head)
  steps = cfg.flow.euler_steps if head == "flow" else cfg.diffusion.inference_steps
  rate = timing.matmul_rate()
  fn, args = tasks.policy_sampler(cfg)
  t = timing.median_ms(lambda: timing.block(fn(*args)), repeats, warmup=2)
  total, weights = flops.sim_chunk(cfg, steps), weight_bytes(cfg, steps)
  return {
    "name": f"sim policy chunk, {head} ({steps} steps)",
    "head": head,
    "steps": steps,
    "chunk_ms": t["ms"],
    "chunk_cpu_ms": t["cpu_ms"],
    "chunk_gflop": total / 1e9,
    "flop_floor_ms": total / (rate["gflops"] * 1e9) * 1e3,
    "weight_mb": weights / 1e6,
    "byte_floor_ms": weights / (bandwidth_gbs * 1e9) * 1e3,
    "matmul_gflops": rate["gflops"],
    "load": timing.load_average(),
  }


def env_step(steps: int, chunk_ms: float | None) -> dict:
  """Physics alone and physics + wrist frame + masks, per step, on the expert's actions."""
  from controlvla_jax.sim.env import MetaWorldEnv

  out = {"name": f"sim environment step ({TASK}, 64 px wrist frame + masks)", "task": TASK}
  for label, render in (("physics", ()), ("rendered", ("wrist_image_left", "object_masks"))):
    with MetaWorldEnv(TASK, render=render) as env:
      env.reset(0)
      times = []
      for _ in range(steps):
        start = time.perf_counter()
        result = env.step(env.expert_action())
        times.append((time.perf_counter() - start) * 1e3)
        if result.success or result.truncated:
          env.reset(0)
      out[f"{label}_ms"] = float(np.median(times))
  queries = TRIAL_STEPS // QUERY_EVERY
  renders = queries * FRAMES_READ
  trial_s = (TRIAL_STEPS - renders) * out["physics_ms"] + renders * out["rendered_ms"]
  out["env_trial_s"] = trial_s / 1e3
  if chunk_ms is not None:
    out["trial_s"] = (trial_s + queries * chunk_ms) / 1e3
  out["load"] = timing.load_average()
  return out


def run(repeats: int, bandwidth_gbs: float, log=print) -> list[dict]:
  out = []
  for batch in BATCHES:
    log(f"sim: train step, batch {batch} ...")
    out.append(train(batch, repeats))
    f = out[-1]
    log(
      f"  {f['step_ms']:.0f} ms/step (CPU {f['step_cpu_ms']:.0f}), floor {f['floor_ms']:.0f} ms, "
      f"{f['utilization']:.0%} of matmul, load {f['load']:.1f}"
    )
  for head in ("diffusion", "flow"):
    log(f"sim: batch-1 chunk, {head} ...")
    out.append(chunk(head, 10, bandwidth_gbs))
  log("sim: environment step ...")
  diffusion = next(f for f in out if f.get("head") == "diffusion")
  out.append(env_step(100, diffusion["chunk_ms"]))
  return out


def rows(results: dict) -> list[tuple[str, str, str, str, str]]:
  out = []
  for f in results.get("sim", []):
    if "step_ms" in f:
      out.append(
        (
          f"train {f['name']}",
          f"{f['step_ms']:.0f} ms (CPU {f['step_cpu_ms']:.0f} ms), "
          f"{1e3 / f['step_ms']:.1f} steps/s, {f['utilization']:.0%} of matmul",
          f"{f['floor_ms']:.0f} ms ({f['gflop']:.2f} GFLOP at {f['matmul_gflops']:.0f} GFLOP/s)",
          f"{f['step_ms'] / f['floor_ms']:.1f}x the floor; need <= 1.5x",
          "met" if f["step_ms"] <= 1.5 * f["floor_ms"] else "MISSED",
        )
      )
    elif "chunk_ms" in f:
      out.append(
        (
          f"batch 1: {f['name']}",
          f"{f['chunk_ms']:.1f} ms (CPU {f['chunk_cpu_ms']:.1f} ms)",
          f"{f['byte_floor_ms']:.2f} ms ({f['weight_mb']:.1f} MB read); "
          f"{f['flop_floor_ms']:.2f} ms ({f['chunk_gflop']:.3f} GFLOP)",
          "-",
          "-",
        )
      )
    else:
      trial = f"; {f['trial_s']:.1f} s per 200-step trial" if "trial_s" in f else ""
      out.append(
        (
          f["name"],
          f"physics {f['physics_ms']:.2f} ms, rendered {f['rendered_ms']:.1f} ms{trial}",
          "-",
          f"environment alone {f['env_trial_s']:.1f} s per trial",
          "-",
        )
      )
  return out


def random_run(workdir: str) -> str:
  """A run directory of the study's cell policy at its random init, written as the trainer
  writes one (config, statistics, a checkpoint) without compiling a step: its trials run to
  the step limit, the slowest trials there are."""
  import dataclasses
  import pathlib

  from controlvla_jax import config as config_lib
  from controlvla_jax.serving.policy import identity_norm_stats
  from controlvla_jax.sim import tasks as task_lib
  from controlvla_jax.training import checkpoints, sharding, state as state_lib

  spec = task_lib.get(TASK)
  cfg = config_lib.get("sim_finetune", [f"train.workdir={workdir}", "train.steps=1"])
  objects = dataclasses.replace(cfg.model.objects, num_objects=len(spec.objects))
  cfg = dataclasses.replace(
    cfg,
    model=cfg.model.replace(objects=objects),
    finetune=dataclasses.replace(cfg.finetune, use_pretrained=False),
    data=dataclasses.replace(cfg.data, image_key="wrist_image_left"),
    task=spec.instruction,
    object_names=tuple(spec.objects),
  )
  setup = state_lib.build(cfg, "finetune", sharding.make_mesh(1))
  state = state_lib.init_state(setup, state_lib.init_params(cfg, setup))
  stats = identity_norm_stats(cfg.model)
  checkpoints.write_run_metadata(pathlib.Path(workdir), cfg, "finetune", stats, None)
  mngr = checkpoints.manager(pathlib.Path(workdir))
  checkpoints.save(mngr, 1, state, state_lib.policy_params(state))
  mngr.wait_until_finished()
  mngr.close()
  return workdir


def eval_rates(run_dir: str, envs: tuple[int, ...], trials: int, log=print) -> list[dict]:
  """Trials/s on the main task, the policy loaded and compiled first: through the server and
  one client (what `evaluate` with one worker does), then with 1..E environments of this
  process and one batched call per query round (sim/parallel.py), on the same layouts."""
  from controlvla_jax.serving import policy as serving_policy
  from controlvla_jax.sim import evaluate, parallel
  from controlvla_jax.training import checkpoints

  run_cfg, _ = checkpoints.read_run_config(run_dir)
  spec = {
    "task": TASK,
    "camera": "gripperPOV",
    "size": run_cfg.model.vision.image_size,
    "max_steps": TRIAL_STEPS,
    "image_key": run_cfg.data.image_key,
    "action_space": run_cfg.data.action_space,
    "policy_render": (run_cfg.data.image_key, "object_masks"),
    "perturbation": None,
    "seed": 0,
    "layout_base": evaluate.EVAL_SEED_OFFSET,
    "offset": evaluate.OFFSET,
    "count": evaluate.COUNT,
    "video_dir": None,
    "num_videos": 0,
    "seed_noise": True,
  }
  policy, task = serving_policy.from_run(run_dir, batch_sizes=parallel.batch_sizes(max(envs)))
  policy.warmup(task)
  arms = [("server, 1 client", None)] + [(f"{e} environments, batched", e) for e in envs]
  out, done = [], {}
  for label, e in arms:
    results: dict = {}
    record = lambda i, r, results=results: results.__setitem__(i, r)
    cpu, start = time.process_time(), time.perf_counter()
    calls = None
    if e is None:
      with evaluate.ServedRun(run_dir) as url:
        start, cpu = time.perf_counter(), time.process_time()
        evaluate.run_trials(spec, list(range(trials)), url, record)
    else:
      lockstep = parallel.run(spec, trials, e, policy, record, evaluate.run_trials_with)
      calls = lockstep.calls
    seconds = time.perf_counter() - start
    done[label] = [results[i] for i in range(trials)]
    out.append(
      {
        "name": f"sim closed-loop evaluation, {label}",
        "envs": e or 1,
        "trials": trials,
        "steps": sum(r.steps for r in done[label]),
        "successes": sum(r.success for r in done[label]),
        "policy_calls": calls,
        "seconds": seconds,
        "cpu_s": time.process_time() - cpu,
        "trials_per_s": trials / seconds,
        "load": timing.load_average(),
      }
    )
    log(f"{label}: {trials / seconds:.3f} trials/s, load {out[-1]['load']:.1f}")
  return out
