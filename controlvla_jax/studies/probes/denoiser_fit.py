"""Can the denoiser fit one fixed batch? Each head's fit of the same 32 training windows.

A policy that cannot reproduce its own training chunks cannot succeed closed loop, whatever the
data. This trains a fresh policy (a sweep arm's model, dropout off) on one fixed batch of a
sweep's demos (no augmentation) and reports, for each target (`diffusion.prediction` epsilon,
sample or v_prediction, or the flow head), the loss and the error of the sampled chunk against
the batch's own chunk (first 8 actions, position, mm), plus the one-step x_0 estimate's error at
several noise levels. Printed as a table, one JSON line per arm appended to `--out`.

  python -m controlvla_jax.studies.probes.denoiser_fit --sweep sim_diagnosis --arm conv_wide \
      --out docs/results/denoiser_fit.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import numpy as np

TARGETS = ("epsilon", "sample", "v_prediction", "flow")
LEVELS = (3, 18, 30, 45)  # DDPM steps of the one-step x_0 estimate (of 50)


def batch_and_stats(sweep_name: str, arm_name: str, batch_size: int):
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax import config as config_lib
  from controlvla_jax.data import pipeline, stats as stats_lib
  from controlvla_jax.studies import sweep as sweep_lib
  from controlvla_jax.text.embedder import TextEmbedder

  sweep = config_lib.load(sweep_name)
  arm = next(a for a in sweep.arms if a.name == arm_name)
  cfg = sweep_lib.arm_config(sweep, arm, 0)
  cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, batch_size=batch_size))
  embed = TextEmbedder(cfg.data.text_encoder, cfg.data.text_cache_dir)
  stats = stats_lib.compute_stats(cfg, embed, progress=False)
  ds = pipeline.make_dataset(cfg, stats, embed, train=False)
  batch = next(iter(ds))
  ds.close()
  return cfg, batch, stats


def model_for(cfg, target: str):
  m = cfg.model.replace(denoiser=dataclasses.replace(cfg.model.denoiser, dropout=0.0))
  if target == "flow":
    return m.replace(head="flow")
  return m.replace(diffusion=dataclasses.replace(m.diffusion, prediction=target))


def fit(mcfg, batch, stats, steps: int, lr: float) -> dict:
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  import jax
  import jax.numpy as jnp
  import optax
  from flax import nnx

  from controlvla_jax.models import diffusion, policy as policy_lib

  model = policy_lib.create(mcfg, jax.random.key(0))
  opt = nnx.Optimizer(model, optax.adamw(lr, b1=0.95, weight_decay=1e-6), wrt=nnx.Param)

  @nnx.jit
  def step(model, opt, batch, rng):
    loss, grads = nnx.value_and_grad(lambda m: m.compute_loss(batch, rng))(model)
    opt.update(model, grads)
    return loss

  @nnx.jit
  def sample(model, obs, rng):
    return model.sample_actions(obs, rng)

  @nnx.jit
  def one_step(model, obs, x_t, t_B):
    memory, control = model.encode_observation(obs)
    return model.denoiser(x_t, t_B, model.denoiser.encode_memory(memory, control))

  truth = stats.unnormalize_actions(np.asarray(batch.actions))
  valid = ~np.asarray(batch.action_is_pad)[:, :8]

  def error_mm(normalized) -> float:
    chunk = stats.unnormalize_actions(np.asarray(normalized))
    return float(
      (np.linalg.norm(chunk[:, :8, :3] - truth[:, :8, :3], axis=-1) * 1000)[valid].mean()
    )

  start, losses = time.perf_counter(), []
  for i in range(steps):
    losses.append(float(step(model, opt, batch, jax.random.key(i + 1))))
  seconds = time.perf_counter() - start
  row = {
    "loss": float(np.mean(losses[-20:])),
    "sampled_mm": error_mm(sample(model, batch.observation, jax.random.key(0))),
    "train_s": round(seconds, 1),
  }
  if mcfg.head == "diffusion":
    acp = diffusion.Schedule.create(mcfg.diffusion).alphas_cumprod
    x0 = jnp.asarray(batch.actions)
    for t in LEVELS:
      noise = jax.random.normal(jax.random.key(100 + t), x0.shape)
      t_B = jnp.full((x0.shape[0],), t, jnp.int32)
      x_t = diffusion.Schedule.create(mcfg.diffusion).add_noise(x0, noise, t_B)
      out = np.asarray(one_step(model, batch.observation, x_t, t_B))
      est, _ = diffusion.x0_and_eps(mcfg.diffusion.prediction, out, np.asarray(x_t), acp[t])
      row[f"x0_mm_t{t}"] = error_mm(np.clip(est, -1, 1))
  return row


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--sweep", default="sim_diagnosis")
  parser.add_argument(
    "--arm", default="conv_wide", help="the sweep arm whose model and data are fit"
  )
  parser.add_argument("--targets", nargs="+", default=list(TARGETS), choices=TARGETS)
  parser.add_argument("--steps", type=int, default=300)
  parser.add_argument("--lr", type=float, default=3e-4)
  parser.add_argument("--batch-size", type=int, default=32)
  parser.add_argument("--out", default=None, help="JSON lines appended here")
  args = parser.parse_args(argv)
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax.data import rlds

  rlds.import_tf()
  cfg, batch, stats = batch_and_stats(args.sweep, args.arm, args.batch_size)
  truth = stats.unnormalize_actions(np.asarray(batch.actions))
  still = float(
    (np.linalg.norm(truth[:, :8, :3], axis=-1) * 1000)[
      ~np.asarray(batch.action_is_pad)[:, :8]
    ].mean()
  )
  print(
    f"{args.sweep}/{args.arm}: {args.batch_size} windows, {args.steps} steps at lr {args.lr}; "
    f"a chunk that does not move errs by {still:.1f} mm"
  )
  print(
    "| target | loss (last 20) | sampled chunk, mm | one-step x_0 at t = "
    + ", ".join(map(str, LEVELS))
    + ", mm | train s | load |"
  )
  print("| --- | --- | --- | --- | --- | --- |")
  for target in args.targets:
    row = {
      "sweep": args.sweep,
      "arm": args.arm,
      "target": target,
      "steps": args.steps,
      "lr": args.lr,
      "batch": args.batch_size,
      "still_mm": round(still, 1),
      **fit(model_for(cfg, target), batch, stats, args.steps, args.lr),
      "load": round(os.getloadavg()[0], 2),
    }
    levels = ", ".join(f"{row[f'x0_mm_t{t}']:.0f}" for t in LEVELS if f"x0_mm_t{t}" in row) or "-"
    print(
      f"| {target} | {row['loss']:.4f} | {row['sampled_mm']:.1f} | {levels} | {row['train_s']:.0f} "
      f"| {row['load']} |",
      flush=True,
    )
    if args.out:
      with open(args.out, "a") as f:
        f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
  main()
