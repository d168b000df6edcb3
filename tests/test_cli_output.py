"""What the CLI prints for a user's mistakes: one line with a hint, before anything slow."""

import argparse
import importlib
import os
import pathlib
import re
import socket
import subprocess
import sys

import pytest

from controlvla_jax import cli

# Runs the CLI in a fresh interpreter and reports what it had imported by the time it exited:
# a mistake caught before the trainer, TensorFlow or a compilation can start.
PROBE = """
import sys
from controlvla_jax import cli
rc = cli.main(sys.argv[1:])
heavy = [m for m in ("tensorflow", "controlvla_jax.training.trainer", "controlvla_jax.data.pipeline")
         if m in sys.modules]
print("exit", rc, "imported", ",".join(heavy) or "-")
"""


def probe(*argv: str):
  p = subprocess.run(
    [sys.executable, "-c", PROBE, *argv],
    capture_output=True,
    text=True,
    timeout=300,
    env={**os.environ, "JAX_PLATFORMS": "cpu"},
  )
  return p.stdout.strip().splitlines()[-1], [line for line in p.stderr.splitlines() if line.strip()]


def test_a_mistyped_override_fails_at_once_in_one_line():
  status, err = probe("pretrain", "--config", "tiny", "--set", "train.steps=abc")
  assert status == "exit 2 imported -", status  # nothing heavy was loaded
  assert len(err) == 1, err
  assert "train.steps" in err[0] and "expects int" in err[0] and "'abc'" in err[0]
  assert "Traceback" not in err[0]
  status, err = probe("info", "--config", "tiny", "--set", "train.steps=abc")
  assert status.startswith("exit 2") and len(err) == 1 and "train.steps" in err[0]


def test_debug_shows_the_traceback():
  status, err = probe("pretrain", "--config", "tiny", "--set", "train.steps=abc", "--debug")
  assert status.startswith("exit 2") and err[0].startswith("Traceback")


@pytest.mark.parametrize(
  "argv, words",
  [
    (
      ["pretrain", "--config", "papr"],
      ["unknown config 'papr'", "'paper' is a model size", "pretrain_droid"],
    ),
    (["info", "--config", "papr"], ["did you mean paper"]),
    (
      ["finetune", "--config", "tiny_finetune", "--pretrained", "no/such/run"],
      ["--pretrained no/such/run does not exist"],
    ),
    (["serve", "--checkpoint", "no/such/run"], ["--checkpoint no/such/run does not exist"]),
    (
      ["pretrain", "--config", "tiny", "--set", "model.vision.weights=no/such.npz"],
      ["model.vision.weights no/such.npz does not exist", "convert-weights"],
    ),
  ],
)
def test_misleading_messages_are_fixed(argv, words, capsys):
  assert cli.main(argv) == 2
  err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
  assert len(err) == 1, err
  for w in words:
    assert w in err[0], (w, err[0])


def test_data_is_checked_before_statistics(tmp_path, capsys):
  (tmp_path / "my_demos" / "1.0.1").mkdir(parents=True)
  (tmp_path / "my_demos" / "1.0.1" / "dataset_info.json").write_text("{}")
  for dataset, words in [("my_demo", "did you mean my_demos"), ("my_demos:1.0.2", "it has 1.0.1")]:
    assert cli.main(["stats", "--data-dir", str(tmp_path), "--dataset", dataset]) == 2
    assert words in capsys.readouterr().err
  assert (
    cli.main(
      [
        "pretrain",
        "--config",
        "tiny",
        "--data-dir",
        str(tmp_path / "nope"),
        "--dataset",
        "my_demos",
      ]
    )
    == 2
  )
  assert "does not exist" in capsys.readouterr().err


def test_one_device_gets_the_fsdp_hint(tmp_path, capsys):
  (tmp_path / "d" / "1.0.1").mkdir(parents=True)
  (tmp_path / "d" / "1.0.1" / "dataset_info.json").write_text("{}")
  import jax

  argv = [
    "pretrain",
    "--config",
    "tiny",
    "--data-dir",
    str(tmp_path),
    "--dataset",
    "d",
    "--workdir",
    str(tmp_path / "run"),
    "--set",
    f"train.fsdp={jax.device_count() + 1}",
  ]
  assert cli.main(argv) == 2
  assert "does not divide" in capsys.readouterr().err
  assert not (tmp_path / "run").exists()  # refused before the run directory was made


def test_serve_refuses_a_busy_port_before_compiling(capsys):
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    s.listen()
    port = s.getsockname()[1]
    assert cli.main(["serve", "--config", "tiny", "--random-init", "--port", str(port)]) == 2
  err = capsys.readouterr().err
  assert f"cannot listen on 127.0.0.1:{port}" in err and "--port" in err


def test_help_shows_defaults(capsys):
  with pytest.raises(SystemExit):
    cli.main(["serve", "--help"])
  out = capsys.readouterr().out
  assert "(default: 8000)" in out and "(default: 127.0.0.1)" not in out  # its help says it already
  with pytest.raises(SystemExit):
    cli.main(["masks", "--help"])
  out = capsys.readouterr().out
  assert "episode_000000.npz" in out and "objects.json" in out  # the files provider's layout


def test_a_data_error_inside_tf_data_is_one_line():
  tf = pytest.importorskip("tensorflow")
  raised = ValueError(
    "episode 3 lacks action_dict/cartesian_position: set data.action_target=observed"
  )

  def bad(x):
    raise raised

  ds = tf.data.Dataset.range(1).map(lambda x: tf.py_function(bad, [x], tf.int64))
  with pytest.raises(Exception) as e:
    next(iter(ds))
  line = cli._user_error_line(e.value)
  assert line == f"{raised} (in the input pipeline; --debug shows where)"
  assert cli._user_error_line(RuntimeError("a bug")) is None  # keeps its traceback


def test_the_readme_names_every_command_and_flag():
  readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
  missing = []
  for name, (module, _) in cli.COMMANDS.items():
    if f"controlvla {name}" not in readme:
      missing.append(f"controlvla {name}")
    parser = argparse.ArgumentParser()
    importlib.import_module(module).add_arguments(parser)
    for action in parser._actions:
      flags = [f for f in action.option_strings if f.startswith("--") and f != "--help"]
      if flags and not any(re.search(re.escape(f) + r"(?![\w-])", readme) for f in flags):
        missing.append(f"{name} {flags[0]}")
  assert not missing, f"not in the README: {missing}"
