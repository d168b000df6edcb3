"""One process of a tiny pre-training through the real input pipeline (optionally one of several
processes through jax.distributed), stopped after `--stop-at` steps or run to the end. Prints one
JSON line: this process's per-step batch digests and what its pipeline handed to the frame stage.
Used by test_resume_processes.py."""

import argparse
import dataclasses
import hashlib
import json
import os


def digest(batch) -> str:
  o = batch.observation
  parts = (o.image, o.proprio, o.text_embedding, batch.actions, batch.action_is_pad)
  return hashlib.sha256(b"".join(x.tobytes() for x in parts)).hexdigest()


def config(workdir: str, data_dir: str, steps: int):
  from controlvla_jax import config as config_lib

  cfg = config_lib.get(
    "tiny",
    [
      f"train.workdir={workdir}",
      f"train.steps={steps}",
      "train.log_every=1",
      "train.checkpoint_every=5",
      "optim.warmup_steps=2",
      "model.vision.depth=1",
      "model.denoiser.depth=1",
      "model.vision.image_size=32",
      "data.batch_size=4",
      "data.shuffle_buffer=16",
      "data.workers=2",
      "data.repeat_frame_prob=0.5",
    ],
  )
  spec = config_lib.DatasetSpec("droidlike", data_dir)
  return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, datasets=(spec,)))


class Stop(Exception):
  pass


def run(workdir: str, data_dir: str, stats_path: str, steps: int, stop_at=None) -> dict:
  """Trains (or resumes) in `workdir` until `stop_at`. Returns the RESULT dict: this process's
  index, its per-step digests, what its pipeline handed to the frame stage, and the error of a
  refusal."""
  import jax

  from controlvla_jax.data.normalize import NormStats
  from controlvla_jax.errors import UserError
  from controlvla_jax.serving.policy import hash_embedder
  from controlvla_jax.training import trainer

  cfg = config(workdir, data_dir, steps)
  stats = NormStats.load(stats_path)
  inner = trainer.pipeline_batches(cfg, stats, hash_embedder(cfg.model.text_dim))
  seen, opened = {}, []

  class Recorder:  # the pipeline's iterator, recording each batch; preempted at stop_at
    def __init__(self, it, start):
      self.it, self.step = it, start
      opened.append(it)

    def position(self):
      return self.it.position()

    def restore(self, position):
      self.it.restore(position)

    def __next__(self):
      if self.step == stop_at:
        raise Stop
      b = next(self.it)
      self.step += 1
      seen[self.step] = digest(b)
      return b

  out = {"process": jax.process_index()}
  try:
    trainer.train(
      cfg,
      "pretrain",
      batches=lambda start: Recorder(inner(start), start),
      stats=stats,
      progress=False,
    )
  except Stop:
    pass
  except UserError as e:
    out["error"] = str(e)
  for it in opened:
    it.close()
  out.update(digests=seen, windows_to_frames=opened[0].host.windows_to_frames if opened else 0)
  return out


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--workdir", required=True)
  p.add_argument("--data-dir", required=True)
  p.add_argument("--stats", required=True)
  p.add_argument("--steps", type=int, required=True)
  p.add_argument("--stop-at", type=int)
  p.add_argument("--processes", type=int, default=1)
  p.add_argument("--process-id", type=int, default=0)
  p.add_argument("--port", type=int, default=0)
  args = p.parse_args()
  os.environ["JAX_PLATFORMS"] = "cpu"
  import jax

  jax.config.update("jax_compilation_cache_dir", os.environ.get("CONTROLVLA_TEST_JAX_CACHE", ""))
  if args.processes > 1:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # As tests/training/mesh_worker.py: the shutdown barrier waits as long as the test does.
    jax.distributed.initialize(
      f"127.0.0.1:{args.port}",
      num_processes=args.processes,
      process_id=args.process_id,
      shutdown_timeout_seconds=600,
    )
  out = run(args.workdir, args.data_dir, args.stats, args.steps, args.stop_at)
  print("RESULT " + json.dumps(out), flush=True)
  if args.processes > 1:
    jax.distributed.shutdown()


if __name__ == "__main__":
  main()
