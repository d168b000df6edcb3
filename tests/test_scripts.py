"""scripts/ holds the fixture generators and the user tools, nothing that writes results (those
are library functions: controlvla_jax/studies/probes/). Each one runs here: a Python script
parses its command line (--help exits 0) in a fresh process, a shell script parses (bash -n).
make_released_parity.py and make_released_pose_parity.py run in a venv of the released code's
stack (torch, diffusers): they are compiled here, and run where that stack is installed."""

import importlib.util
import pathlib
import subprocess
import sys

import pytest

SCRIPTS = pathlib.Path(__file__).resolve().parents[1] / "scripts"
NEEDS = {
  "make_released_parity.py": ("torch", "diffusers"),
  "make_released_pose_parity.py": ("torch", "diffusers"),
}


def test_scripts_holds_only_fixture_generators_and_user_tools():
  assert sorted(p.name for p in SCRIPTS.iterdir() if p.is_file()) == [
    "client_fresh_venv.sh",  # the client in a venv of its own
    "client_round_trip.py",  # one robot-side round trip (run by the fresh-venv check)
    "make_clip_reference.py",  # tests/fixtures: CLIP's reference outputs
    "make_minilm_reference.py",  # tests/fixtures: MiniLM's reference embeddings
    "make_released_parity.py",  # tests/fixtures: the released code's outputs
    "make_released_pose_parity.py",  # tests/fixtures: the released code's pose-level case
    "wheel_check.sh",  # the project installed from its wheels
  ]


@pytest.mark.parametrize("name", sorted(p.name for p in SCRIPTS.glob("*.py")))
def test_a_python_script_parses_its_command_line(name):
  path = SCRIPTS / name
  compile(path.read_text(), str(path), "exec")
  missing = [m for m in NEEDS.get(name, ()) if importlib.util.find_spec(m) is None]
  if missing:
    pytest.skip(f"{name} runs where {', '.join(missing)} are installed")
  out = subprocess.run(
    [sys.executable, str(path), "--help"], capture_output=True, text=True, timeout=120
  )
  assert out.returncode == 0, out.stderr
  assert "usage:" in out.stdout


@pytest.mark.parametrize("name", sorted(p.name for p in SCRIPTS.glob("*.sh")))
def test_a_shell_script_parses(name):
  out = subprocess.run(["bash", "-n", str(SCRIPTS / name)], capture_output=True, text=True)
  assert out.returncode == 0, out.stderr
