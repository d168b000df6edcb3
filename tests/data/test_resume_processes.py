"""Resume without replay through the trainer's checkpoints as 2 processes (jax.distributed on
localhost): each process restores its own data position, the batches after the resume are the
uninterrupted stream's (bitwise), and what the resumed pipeline hands to the frame stage is what
its remaining steps need, not the steps before the checkpoint. A resume with another number of
processes is refused with a clear error. (The same for one process, in the test's own process:
tests/data/test_training_resume.py.)"""

import itertools
import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import pytest

from controlvla_jax.data import pipeline, stats as stats_lib
from controlvla_jax.serving.policy import hash_embedder

WORKER = pathlib.Path(__file__).with_name("resume_worker.py")
STEPS, STOP = 16, 10

sys.path.insert(0, str(WORKER.parent))
import resume_worker  # noqa: E402


def _port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _launch(processes: int, workdir, data_dir, stats, stop=None) -> list[dict]:
  env = {**os.environ, "CONTROLVLA_TEST_JAX_CACHE": str(jax.config.jax_compilation_cache_dir or "")}
  env["XLA_FLAGS"] = os.environ.get("CONTROLVLA_TEST_XLA_FLAGS", "")
  port = _port()
  cmd = [
    sys.executable,
    str(WORKER),
    "--workdir",
    str(workdir),
    "--data-dir",
    str(data_dir),
    "--stats",
    str(stats),
    "--steps",
    str(STEPS),
    "--processes",
    str(processes),
    "--port",
    str(port),
  ] + (["--stop-at", str(stop)] if stop else [])
  procs = [
    subprocess.Popen(
      cmd + ["--process-id", str(i)],
      stdout=subprocess.PIPE,
      stderr=subprocess.PIPE,
      text=True,
      env=env,
    )
    for i in range(processes)
  ]
  results = []
  for proc in procs:
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err[-4000:]
    line = next(x for x in out.splitlines() if x.startswith("RESULT "))
    results.append(json.loads(line[len("RESULT ") :]))
  return sorted(results, key=lambda r: r["process"])


def _uninterrupted(cfg, stats, pi: int, pc: int) -> dict[str, str]:
  """The digests of this host's first STEPS batches, straight from the pipeline."""
  with pipeline.make_dataset(
    cfg, stats, hash_embedder(cfg.model.text_dim), train=True, process_index=pi, process_count=pc
  ) as it:
    return {str(s + 1): resume_worker.digest(b) for s, b in enumerate(itertools.islice(it, STEPS))}


@pytest.mark.slow
def test_no_replay_resume_through_checkpoints(droidlike_dir, tmp_path):
  processes = 2
  cfg = resume_worker.config(str(tmp_path / "run"), str(droidlike_dir), STEPS)
  stats = stats_lib.compute_stats(cfg, progress=False)
  stats.save(tmp_path / "stats.json")
  first = _launch(processes, tmp_path / "run", droidlike_dir, tmp_path / "stats.json", stop=STOP)
  resumed = _launch(processes, tmp_path / "run", droidlike_dir, tmp_path / "stats.json")
  local = cfg.data.batch_size // processes
  for pi in range(processes):
    want = _uninterrupted(cfg, stats, pi, processes)
    assert first[pi]["digests"] == {k: v for k, v in want.items() if int(k) <= STOP}
    assert resumed[pi]["digests"] == {k: v for k, v in want.items() if int(k) > STOP}
    ahead = (pipeline.PREFETCH + 1) * local + max(2 * local, 4 * 2)
    assert resumed[pi]["windows_to_frames"] <= (STEPS - STOP) * local + ahead < STEPS * local
  # One process (this one) resuming the 2-process run.
  other = resume_worker.run(
    str(tmp_path / "run"), str(droidlike_dir), tmp_path / "stats.json", STEPS
  )
  assert "data positions are for 2 processes, this run has 1" in other["error"]
  assert not other["digests"]
