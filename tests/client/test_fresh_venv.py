"""The client as a robot computer installs it: a fresh venv with NumPy 1.x and no JAX, then
`pip install packages/controlvla-client`, then a round trip against
`controlvla serve --config tiny --random-init` (about 15 s; needs PyPI, or a local mirror, for
numpy, msgpack and websockets). scripts/client_fresh_venv.sh is the same check outside pytest."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

ROOT = pathlib.Path(__file__).resolve().parents[2]

# What the robot computer runs; scripts/client_fresh_venv.sh runs it too.
ROUND_TRIP = ROOT / "scripts" / "client_round_trip.py"


def _fresh_client_venv(path: pathlib.Path) -> pathlib.Path:
  """A venv with NumPy 1.x and the client package (not editable) in it; returns its python."""
  # Built from a copy: pip builds in the source tree and would leave build/ in the checkout.
  source = shutil.copytree(
    ROOT / "packages" / "controlvla-client",
    path / "controlvla-client",
    ignore=shutil.ignore_patterns("build", "*.egg-info"),
  )
  subprocess.run([sys.executable, "-m", "venv", str(path / "venv")], check=True)
  python = path / "venv" / "bin" / "python"
  pip = [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
  subprocess.run([*pip, "numpy<2"], check=True)
  subprocess.run([*pip, str(source)], check=True)
  return python


@pytest.mark.skipif(sys.version_info >= (3, 13), reason="NumPy 1.x has no wheels for Python 3.13+")
def test_round_trip_from_a_fresh_numpy1_venv_without_jax(tmp_path, cli_server):
  server = cli_server("--config", "tiny", "--random-init")  # compiles while the venv is built
  python = _fresh_client_venv(tmp_path)
  env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
  out = subprocess.run(
    [str(python), str(ROUND_TRIP), server.url()],
    cwd=tmp_path,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert out.returncode == 0, out.stderr
  assert server.stop() == 0, server.output()
  got = json.loads(out.stdout)
  assert got["numpy"].startswith("1."), got["numpy"]
  assert got["found"] == [], f"the fresh venv can import {got['found']}"
  assert pathlib.Path(got["client_file"]).is_relative_to(tmp_path / "venv"), got["client_file"]
  meta = got["meta"]
  assert got["actions"] == [[meta["action_horizon"], meta["action_dim"]], "<f4"]
  assert got["health"] and got["queries"] == 2 and got["same_first_chunk"], got
