"""Runs a short tiny pre-training on N local CPU devices (optionally as one of several processes)
and prints one JSON line: losses per step and parameter bytes. Used by test_multidevice.py."""

import argparse
import json
import os
import time


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--devices", type=int, default=1)
  p.add_argument("--fsdp", type=int, default=1)
  p.add_argument("--processes", type=int, default=1)
  p.add_argument("--process-id", type=int, default=0)
  p.add_argument("--port", type=int, default=0)
  p.add_argument("--workdir", required=True)
  p.add_argument("--first-batch-delay", type=float, default=0.0)  # seconds, before batch 1
  args = p.parse_args()
  os.environ["XLA_FLAGS"] = (
    os.environ.get("CONTROLVLA_TEST_XLA_FLAGS", "")
    + f" --xla_force_host_platform_device_count={args.devices}"
  )
  os.environ["JAX_PLATFORMS"] = "cpu"
  import jax

  jax.config.update("jax_compilation_cache_dir", os.environ.get("CONTROLVLA_TEST_JAX_CACHE", ""))
  if args.processes > 1:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # The shutdown barrier waits as long as the test waits for a process (600 s), not JAX's 300:
    # on an oversubscribed CI machine one process may finish minutes after the other.
    jax.distributed.initialize(
      f"127.0.0.1:{args.port}",
      num_processes=args.processes,
      process_id=args.process_id,
      shutdown_timeout_seconds=600,
    )
  from controlvla_jax import config as config_lib
  from controlvla_jax.serving.policy import identity_norm_stats
  from controlvla_jax.training import sharding, trainer

  cfg = config_lib.get(
    "tiny",
    [
      f"train.workdir={args.workdir}",
      "train.steps=3",
      "train.log_every=1",
      "train.checkpoint_every=3",
      f"train.fsdp={args.fsdp}",
      "train.fsdp_min_size=1024",
      "data.batch_size=8",
      "optim.warmup_steps=1",
      "model.vision.depth=1",
      "model.denoiser.depth=1",
      "train.tensorboard=false",  # fake batches: no TensorFlow import for the mirror
    ],
  )
  per_host = cfg.data.batch_size // jax.process_count()

  def batches(start):  # the same global batch in every layout; each host takes its rows
    time.sleep(args.first_batch_delay)  # a host that reaches its first step late
    step = start
    while True:
      full = cfg.model.fake_batch(cfg.data.batch_size, seed=step)
      lo = jax.process_index() * per_host
      yield jax.tree.map(lambda x, lo=lo: x[lo : lo + per_host], full)
      step += 1

  state = trainer.train(
    cfg, "pretrain", batches=batches, stats=identity_norm_stats(cfg.model), progress=False
  )
  params = state.trainable
  total = sum(x.nbytes for x in jax.tree.leaves(params))
  out = {
    "devices": jax.device_count(),
    "processes": jax.process_count(),
    "param_bytes_total": total,
    "param_bytes_per_device": sharding.per_device_bytes(params),
  }
  if jax.process_index() == 0:
    with open(os.path.join(args.workdir, "metrics.jsonl")) as f:
      rows = [json.loads(line) for line in f]
    out["losses"] = [r["loss"] for r in rows]
  print("RESULT " + json.dumps(out), flush=True)
  if args.processes > 1:
    jax.distributed.shutdown()


if __name__ == "__main__":
  main()
