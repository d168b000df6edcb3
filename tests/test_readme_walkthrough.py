"""The README's own-data walk-through, run as written in an empty folder: example episodes ->
DROID-schema dataset -> masks from files -> pre-training -> fine-tuning (the
paper's recipe, the released proprio) -> serving, then the README's dependency-free client
snippet against that server: it must get absolute targets, the reply's actions composed with the
pose it sent. The only change: the two training commands get a few steps (an extra --set)
instead of the configs' hundreds, and `.venv/bin/` is this interpreter's environment."""

import json
import os
import pathlib
import re
import shlex
import subprocess
import sys

import jax
import numpy as np
import pytest

from controlvla_jax.data import actions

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
  """`.venv/bin/controlvla ...` (what the set-up command installs) with this interpreter."""
  assert argv[0] == ".venv/bin/controlvla", argv
  return [sys.executable, "-m", "controlvla_jax.cli", *argv[1:]]


@pytest.mark.slow
def test_readme_own_data_block(tmp_path, monkeypatch, cli_server):
  steps = commands(block_after("### Your own data, end to end", "bash"))
  assert [s[1] for s in steps] == [
    "convert",
    "convert",
    "masks",
    "pretrain",
    "finetune",
    "serve",
  ]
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
  shown = "{k: v.tolist() for k, v in dict(pose=pose, targets=targets, actions=actions).items()}"
  check = snippet.replace("ws://127.0.0.1:8000/", url) + (
    f"\nimport json; print(json.dumps(dict(meta=meta, **{shown})))\n"
  )
  p = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-3000:]
  got = json.loads(p.stdout.strip().splitlines()[-1])
  meta = got["meta"]
  assert meta["proprio"] == "relative" and meta["uses_object_branch"] and meta["num_objects"] == 2
  targets, acts = np.array(got["targets"]), np.array(got["actions"])
  assert targets.shape == acts.shape == (16, 10)
  want = actions.absolute_targets(np.array(got["pose"]), acts, meta["action_space"])
  np.testing.assert_allclose(targets, want, atol=1e-5)  # executable: composed with the sent pose
  assert not np.allclose(targets, acts, atol=1e-3)  # and not the relative actions themselves
  assert server.stop() == 0, server.output()
