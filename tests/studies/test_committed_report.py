"""The committed study's report is a pure function of its committed results: composed again from
docs/results/sim_study (no run folder, no dataset), it is RESULTS.md's section to the letter."""

import pathlib
import re

from controlvla_jax import config as config_lib
from controlvla_jax.studies import report, trials

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_the_committed_section_is_composed_again_from_the_committed_results(monkeypatch):
  monkeypatch.chdir(ROOT)  # the config names its results folder relative to the repository
  cfg = config_lib.load("sim_study")
  md = report.markdown(cfg, trials.read_trials(cfg), None, "docs/results/sim_study/")
  text = (ROOT / cfg.results_md).read_text()
  section = re.search(r"<!-- study:sim_study -->\n(.*?)<!-- /study:sim_study -->", text, re.S)
  assert md == section.group(1)
