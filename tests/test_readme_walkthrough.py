"""The README's own-data walk-through, run as written in an empty folder: example episodes ->
DROID-schema dataset -> masks from files -> statistics -> pre-training -> fine-tuning -> serving,
then the README's dependency-free client snippet against that server. The only change: the two
training commands get a few steps (an extra --set) instead of the configs' hundreds."""

import os
import pathlib
import re
import shlex
import subprocess
import sys

import jax
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
FEW_STEPS = [
  "--no-progress",
  "--set",
  "train.steps=2",
  "train.log_every=1",
  "train.checkpoint_every=2",
  "data.batch_size=4",
  "data.shuffle_buffer=64",
]


def block_after(heading: str, lang: str) -> str:
  """The first ```lang code block after `heading` in the README."""
  text = (ROOT / "README.md").read_text()
  match = re.compile(rf"```{lang}\n(.*?)```", re.S).search(text, text.index(heading))
  return match.group(1)


def commands(block: str) -> list[list[str]]:
  lines = block.replace("\\\n", " ").splitlines()
  return [shlex.split(line, comments=True) for line in lines if shlex.split(line, comments=True)]


def local(argv: list[str]) -> list[str]:
  """`python ...` and `controlvla ...` with this interpreter (the test's environment)."""
  if argv[0] == "python":
    return [sys.executable, *argv[1:]]
  assert argv[0] == "controlvla", argv
  return [sys.executable, "-m", "controlvla_jax.cli", *argv[1:]]


@pytest.mark.slow
def test_the_own_data_walkthrough_runs_as_written(tmp_path, monkeypatch, cli_server):
  steps = commands(block_after("### Your own data, end to end", "bash"))
  assert [s[1] if s[0] == "controlvla" else s[0] for s in steps] == [
    "python",
    "python",
    "masks",
    "stats",
    "pretrain",
    "finetune",
    "serve",
  ]
  (tmp_path / "scripts").symlink_to(ROOT / "scripts")
  monkeypatch.chdir(tmp_path)
  env = {
    **os.environ,
    "JAX_PLATFORMS": "cpu",
    "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir),
  }
  for argv in steps[:-1]:
    argv = local(argv) + (FEW_STEPS if argv[1] in ("pretrain", "finetune") else [])
    p = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, f"{shlex.join(argv)}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
  assert "resumed" not in p.stdout and "finetune done: step 2" in p.stdout

  server = cli_server(*steps[-1][2:])  # `serve --checkpoint runs/my_finetune ...`, on a free port
  url = server.url()
  snippet = block_after("### A client without this package", "python")
  assert "ws://127.0.0.1:8000/" in snippet and 'if "error" in reply' in snippet
  check = (
    snippet.replace("ws://127.0.0.1:8000/", url)
    + "\nprint(actions.shape, meta['uses_object_branch'], meta['num_objects'])\n"
  )
  p = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-3000:]
  assert p.stdout.split() == ["(16,", "10)", "True", "2"], p.stdout
  assert server.stop() == 0, server.output()
