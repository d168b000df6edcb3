"""A tiny pre-training in its own process (optionally one of two), for the faults that need one:
a real signal, a peer that dies. Its batches come from a resumable stream (position() and
restore(), as data/batches.Batches) whose positions are this process's own (process k's start at
1000 k), so a resume that restores another process's position, or none, shows. It prints
`BATCH <i> at <position>` (flushed) as the loop asks for each batch, then waits `--pause` seconds
at batch `--pause-at` (so a signal sent on that line lands inside that step), or kills itself at
batch `--die-at`. Used by test_faults.py."""

import argparse
import os
import signal
import sys
import time


class Stream:
  """Batch `i` of this process is rows [k * per_host, (k + 1) * per_host) of the global fake
  batch of seed `offset + i` (offset 1000 k): one process's batches equal an uninterrupted
  run's of batches_of (test_faults.py)."""

  def __init__(self, cfg, args, process_index: int, per_host: int):
    self.cfg, self.args, self.per_host = cfg, args, per_host
    self.offset, self.lo = 1000 * process_index, process_index * per_host
    self.at = self.offset

  def position(self) -> dict:
    return {"at": self.at}

  def restore(self, position: dict) -> None:
    self.at = position["at"]

  def __iter__(self):
    return self

  def __next__(self):
    i = self.at - self.offset
    print(f"BATCH {i} at {self.at}", flush=True)
    if i == self.args.die_at:
      os.kill(os.getpid(), signal.SIGKILL)
    if i == self.args.pause_at:  # short sleeps: Python runs a signal's handler within 50 ms
      end = time.monotonic() + self.args.pause
      while time.monotonic() < end:
        time.sleep(0.05)
    full = self.cfg.model.fake_batch(self.cfg.data.batch_size, seed=self.at)
    self.at += 1
    import jax

    return jax.tree.map(lambda x: x[self.lo : self.lo + self.per_host], full)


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
  p.add_argument("--peer-timeout", type=float, default=10.0)  # train.peer_timeout_s
  args = p.parse_args()
  os.environ["JAX_PLATFORMS"] = "cpu"
  import jax

  from controlvla_jax.training import peers

  jax.config.update("jax_compilation_cache_dir", os.environ.get("CONTROLVLA_TEST_JAX_CACHE", ""))
  if args.processes > 1:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
      f"127.0.0.1:{args.port}",
      num_processes=args.processes,
      process_id=args.process_id,
      heartbeat_timeout_seconds=peers.heartbeat_s(args.peer_timeout),
      shutdown_timeout_seconds=120,
    )
  sys.path.insert(0, os.path.dirname(__file__))
  import test_faults

  cfg = test_faults.tiny_cfg(
    args.workdir, f"train.steps={args.steps}", f"train.peer_timeout_s={args.peer_timeout}"
  )
  per_host = cfg.data.batch_size // jax.process_count()
  stream = Stream(cfg, args, jax.process_index(), per_host)
  test_faults.run(cfg, batches=lambda start: stream)
  print("FINISHED", flush=True)
  if args.processes > 1:
    jax.distributed.shutdown()


if __name__ == "__main__":
  main()
