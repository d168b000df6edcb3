"""Every probe runs as `python -m controlvla_jax.studies.probes.NAME`: it imports and its command
line parses (--help exits 0 and names its options). What each one measures is tested beside it
where it can be without rollouts (test_first_frames.py, test_grasp_failures.py)."""

import importlib
import pkgutil

import pytest

from controlvla_jax.studies import probes

NAMES = sorted(m.name for m in pkgutil.iter_modules(probes.__path__))


def test_the_package_doc_lists_every_probe():
  assert NAMES and all(f"{name}.py" in probes.__doc__ for name in NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_a_probe_parses_its_command_line(name, capsys):
  module = importlib.import_module(f"controlvla_jax.studies.probes.{name}")
  with pytest.raises(SystemExit) as exit_:
    module.main(["--help"])
  assert exit_.value.code == 0
  assert "--" in capsys.readouterr().out  # its options
