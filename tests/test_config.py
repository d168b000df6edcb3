"""Typed overrides, config lookup (by name, by path, from a wheel's layout) and the config diff."""

import os
import pathlib
import shutil
import subprocess
import sys
import zipfile

import pytest

from controlvla_jax import config as config_lib
from controlvla_jax.errors import UserError


@pytest.fixture(scope="module")
def tiny():
  return config_lib.get("tiny")


@pytest.mark.parametrize(
  "item, key, value",
  [
    ("train.steps=5", "train.steps", 5),
    ("optim.lr=1", "optim.lr", 1.0),  # an int literal is a fine float
    ("optim.lr=3e-4", "optim.lr", 3e-4),
    ("data.augment=false", "data.augment", False),
    ("data.augment=True", "data.augment", True),
    ("data.color_jitter=[0.1, 0.2, 0.3, 0.4]", "data.color_jitter", (0.1, 0.2, 0.3, 0.4)),
    ("data.stats_path=None", "data.stats_path", None),
    ("data.stats_path=/data/stats.json", "data.stats_path", "/data/stats.json"),
    ("task=put the cube in the bowl", "task", "put the cube in the bowl"),  # bare text
    ("task='quoted text'", "task", "quoted text"),
    ("task=123", "task", "123"),  # a str field keeps the text
    ("object_names=['cube', 'bowl']", "object_names", ("cube", "bowl")),
    ("model.vision={'width': 32, 'depth': 1}", "model.vision.width", 32),
    (
      "data.datasets=[{'name': 'a', 'data_dir': '/d', 'weight': 2}]",
      "data.datasets",
      ({"name": "a", "data_dir": "/d", "weight": 2.0, "split": "train"},),
    ),
  ],
)
def test_overrides_are_parsed_for_the_fields_type(tiny, item, key, value):
  out = config_lib.override(tiny, [item])
  got = config_lib.flatten(out)[key]
  assert got == value and type(got) is type(value)
  if key == "data.datasets":
    assert out.data.datasets == (config_lib.DatasetSpec("a", "/d", weight=2.0),)


@pytest.mark.parametrize(
  "item, words",
  [
    ("train.steps=abc", ["train.steps", "int", "'abc'"]),
    ("train.steps=5.0", ["train.steps", "int", "5.0"]),
    ("data.augment=1", ["data.augment", "bool", "1"]),
    ("model.vision.image_size=True", ["model.vision.image_size", "int", "True"]),
    ("data.color_jitter=[0.1]", ["data.color_jitter", "4 values", "[0.1]"]),
    ("object_names=cube", ["object_names", "tuple[str, ...]", "'cube'"]),
    ("model.vision=3", ["model.vision", "VisionConfig", "3"]),
    ("data.datasets=[{'name': 'a'}]", ["data.datasets[0]", "data_dir"]),
    ("data.datasets=[{'name': 'a', 'data_dir': 'd', 'wieght': 2}]", ["wieght", "weight"]),
    ("train.stpes=4", ["train.stpes", "did you mean train.steps"]),
    ("steps=4", ["'steps'", "train.steps"]),
    ("train.steps", ["KEY=VALUE"]),
  ],
)
def test_a_wrong_key_type_or_value_is_refused_by_name(tiny, item, words):
  with pytest.raises(UserError) as e:
    config_lib.override(tiny, [item])
  for w in words:
    assert w in str(e.value), (w, str(e.value))


@pytest.mark.parametrize(
  "item, key",
  [
    ("train.steps=0", "train.steps"),
    ("data.batch_size=-2", "data.batch_size"),
    ("data.crop_scale=1.5", "data.crop_scale"),
  ],
)
def test_values_the_type_cannot_rule_out_are_checked(item, key):
  with pytest.raises(UserError, match=key):
    config_lib.get("tiny", [item])


def test_unknown_names_get_a_suggestion():
  with pytest.raises(UserError) as e:
    config_lib.get("tiny_fine")
  assert "did you mean tiny_finetune" in str(e.value)
  with pytest.raises(UserError) as e:
    config_lib.get("papr")  # the model size "paper" is not an experiment
  assert "'paper' is a model size" in str(e.value) and "pretrain_droid" in str(e.value)


def test_a_config_can_be_a_file_path(tmp_path):
  path = tmp_path / "my_experiment.py"
  path.write_text(
    "import dataclasses\nfrom controlvla_jax import config as c\n\n"
    "def get_config():\n"
    "  return dataclasses.replace(c.get('tiny'), task='stack the cups')\n"
  )
  cfg = config_lib.get(str(path), ["train.steps=7"])
  assert cfg.task == "stack the cups" and cfg.train.steps == 7
  with pytest.raises(UserError, match="does not exist"):
    config_lib.get(str(tmp_path / "missing.py"))
  (tmp_path / "empty.py").write_text("x = 1\n")
  with pytest.raises(UserError, match="get_config"):
    config_lib.get(str(tmp_path / "empty.py"))


def test_a_built_wheel_carries_the_configs(tmp_path):
  """The wheel holds configs/ as controlvla_jax/configs/, and a config loads from it by name."""
  root = pathlib.Path(__file__).resolve().parents[1]
  src = tmp_path / "src"
  for name in ("pyproject.toml", "setup.py", "README.md"):
    (src / name).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(root / name, src / name)
  for name in ("controlvla_jax", "configs"):
    shutil.copytree(root / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
  subprocess.run(
    [
      sys.executable,
      "-m",
      "pip",
      "wheel",
      "-q",
      "--no-deps",
      "--no-build-isolation",
      "-w",
      str(tmp_path / "dist"),
      str(src),
    ],
    check=True,
    capture_output=True,
  )
  wheel = next((tmp_path / "dist").glob("controlvla_jax-*.whl"))
  with zipfile.ZipFile(wheel) as z:
    assert "controlvla_jax/configs/tiny.py" in z.namelist()
    z.extractall(tmp_path / "site")
  check = (
    "from controlvla_jax import config; "
    "print(config.CONFIG_DIR.relative_to(config.CONFIG_DIR.parents[1]), config.get('tiny').model.name)"
  )
  out = subprocess.run(
    [sys.executable, "-c", check],
    cwd=tmp_path,
    capture_output=True,
    text=True,
    env={**os.environ, "PYTHONPATH": str(tmp_path / "site")},
    check=True,
  )
  assert out.stdout.split() == ["controlvla_jax/configs", "tiny"], out.stderr[-2000:]


def test_json_round_trip_checks_types(tiny):
  d = config_lib.to_dict(tiny)
  assert config_lib.from_dict(config_lib.ExperimentConfig, d) == tiny
  d["train"]["steps"] = "abc"
  with pytest.raises(UserError, match="train.steps expects int"):
    config_lib.from_dict(config_lib.ExperimentConfig, d)


def test_diff_names_dotted_keys(tiny):
  other = config_lib.override(tiny, ["model.denoiser.depth=3", "train.steps=9"])
  assert config_lib.diff(tiny, other) == [
    ("model.denoiser.depth", tiny.model.denoiser.depth, 3),
    ("train.steps", tiny.train.steps, 9),
  ]
