"""The same run on 1 device, on an 8-device (data x fsdp) mesh, and as 2 processes x 4 devices
through jax.distributed on localhost: the same losses, with parameters really sharded."""

import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

WORKER = pathlib.Path(__file__).with_name("mesh_worker.py")


def _env():
  env = dict(os.environ)
  env["CONTROLVLA_TEST_JAX_CACHE"] = str(jax.config.jax_compilation_cache_dir or "")
  env["XLA_FLAGS"] = os.environ.get("CONTROLVLA_TEST_XLA_FLAGS", "")
  return env


def _launch(workdir, devices, fsdp, processes=1, process_id=0, port=0, delay=0.0):
  cmd = [
    sys.executable,
    str(WORKER),
    "--workdir",
    str(workdir),
    "--devices",
    str(devices),
    "--fsdp",
    str(fsdp),
    "--processes",
    str(processes),
    "--process-id",
    str(process_id),
    "--port",
    str(port),
    "--first-batch-delay",
    str(delay),
  ]
  return subprocess.Popen(
    cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env()
  )


def _result(proc, timeout=600):
  out, err = proc.communicate(timeout=timeout)
  assert proc.returncode == 0, err[-4000:]
  line = next(x for x in out.splitlines() if x.startswith("RESULT "))
  return json.loads(line[len("RESULT ") :])


@pytest.fixture(scope="module")
def single(tmp_path_factory):
  return _result(_launch(tmp_path_factory.mktemp("one"), devices=1, fsdp=1))


def test_eight_devices_fsdp_matches_one_device(single, tmp_path):
  eight = _result(_launch(tmp_path, devices=8, fsdp=4))
  assert eight["devices"] == 8
  np.testing.assert_allclose(eight["losses"], single["losses"], rtol=2e-5)
  assert eight["param_bytes_per_device"] < 0.5 * eight["param_bytes_total"]
  assert single["param_bytes_per_device"] == single["param_bytes_total"]


@pytest.mark.slow
def test_two_processes_four_devices_each(single, tmp_path):
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  # Process 1 reaches its first step 35 s after process 0: longer than CPU collectives wait for a
  # peer (30 s), so the trainer must hold process 0 back until process 1 has compiled too.
  procs = [
    _launch(tmp_path, devices=4, fsdp=2, processes=2, process_id=i, port=port, delay=35.0 * i)
    for i in range(2)
  ]
  results = [_result(p) for p in procs]
  assert all(r["devices"] == 8 and r["processes"] == 2 for r in results)
  np.testing.assert_allclose(results[0]["losses"], single["losses"], rtol=2e-5)
  assert results[0]["param_bytes_per_device"] < results[0]["param_bytes_total"]
