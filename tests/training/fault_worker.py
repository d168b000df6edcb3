"""A tiny pre-training in its own process (optionally one of two), for the faults that need one:
a real signal, a peer that dies. It prints `BATCH <i>` (flushed) as the loop asks for each batch,
then waits `--pause` seconds at batch `--pause-at` (so a signal sent on that line lands inside
that step), or kills itself at batch `--die-at`. Used by test_faults.py."""

import argparse
import os
import signal
import sys
import time


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--workdir", required=True)
  p.add_argument("--steps", type=int, default=4)
  p.add_argument("--processes", type=int, default=1)
  p.add_argument("--process-id", type=int, default=0)
  p.add_argument("--port", type=int, default=0)
  p.add_argument("--pause-at", type=int, default=-1)
  p.add_argument("--pause", type=float, default=0.0)
  p.add_argument("--die-at", type=int, default=-1)
  p.add_argument("--heartbeat", type=int, default=10)  # seconds before a silent peer is lost
  args = p.parse_args()
  os.environ["JAX_PLATFORMS"] = "cpu"
  import jax

  jax.config.update("jax_compilation_cache_dir", os.environ.get("CONTROLVLA_TEST_JAX_CACHE", ""))
  if args.processes > 1:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
      f"127.0.0.1:{args.port}",
      num_processes=args.processes,
      process_id=args.process_id,
      heartbeat_timeout_seconds=args.heartbeat,
      shutdown_timeout_seconds=120,
    )
  sys.path.insert(0, os.path.dirname(__file__))
  import test_faults

  cfg = test_faults.tiny_cfg(args.workdir, f"train.steps={args.steps}")
  per_host = cfg.data.batch_size // jax.process_count()

  def batches(start):
    step = start
    while True:
      print(f"BATCH {step}", flush=True)
      if step == args.die_at:
        os.kill(os.getpid(), signal.SIGKILL)
      if step == args.pause_at:  # short sleeps: Python runs a signal's handler within 50 ms
        end = time.monotonic() + args.pause
        while time.monotonic() < end:
          time.sleep(0.05)
      full = cfg.model.fake_batch(cfg.data.batch_size, seed=step)
      lo = jax.process_index() * per_host
      yield jax.tree.map(lambda x, lo=lo: x[lo : lo + per_host], full)
      step += 1

  test_faults.run(cfg, batches=batches)
  print("FINISHED", flush=True)
  if args.processes > 1:
    jax.distributed.shutdown()


if __name__ == "__main__":
  main()
