"""`controlvla finetune` refuses a dataset it cannot train on in one line, before any model loads
and without writing its run directory: no masks, the wrong schema, another object count, and
`object_names` that are not the names the masks were made with (order included)."""

import json

import numpy as np
import pytest

from controlvla_jax import cli, config as config_lib
from controlvla_jax.data import writer
from controlvla_jax.objects import provenance
from controlvla_jax.training import trainer

H = W = 16


def episode(T: int = 4, n: int = 0) -> dict:
  r = np.random.default_rng(T)
  obs = {
    "wrist_image_left": r.integers(0, 255, (T, H, W, 3), dtype=np.uint8),
    "cartesian_position": r.normal(size=(T, 6)),
    "gripper_position": r.uniform(size=(T, 1)),
  }
  if n:
    obs["object_masks"] = np.ones((T, n, H, W), np.uint8)
  steps = {"observation": obs, "action": r.normal(size=(T, 7)), "language_instruction": "go"}
  return {"steps": steps, "episode_metadata": {"file_path": f"ep{T}"}}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  """A pre-training run directory (config + a checkpoint folder) and three datasets."""
  root = tmp_path_factory.mktemp("finetune_checks")
  pre = root / "pretrain"
  (pre / "checkpoints" / "2").mkdir(parents=True)
  cfg = config_lib.get("tiny")
  record = {"phase": "pretrain", "config": config_lib.to_dict(cfg), "pretrained": None}
  (pre / "config.json").write_text(json.dumps(record))
  data = root / "data"
  write = lambda name, n: writer.write_dataset(
    [episode(4, n), episode(5, n)], str(data), name, image_shape=(H, W, 3), num_objects=n
  )
  write("plain", 0)
  masked = write("masked", 2)
  provenance.write(masked, {"objects": ["object 0", "object 1"], "provider": "files M"})
  write("three", 3)
  return root


@pytest.fixture
def no_training(monkeypatch):
  """Fails the test if the trainer is reached: every refusal must come before it."""

  def train(*args, **kwargs):
    raise AssertionError("the trainer was reached")

  monkeypatch.setattr(trainer, "train", train)


def finetune(setup, dataset: str, *sets: str) -> list[str]:
  argv = ["finetune", "--config", "tiny_finetune", "--pretrained", str(setup / "pretrain")]
  argv += ["--data-dir", str(setup / "data"), "--dataset", dataset]
  return [*argv, "--workdir", str(setup / "run"), "--set", *sets]


def refusal(capsys, argv) -> str:
  assert cli.main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1, err
  return err


def test_finetune_refuses_before_loading(setup, capsys, no_training):
  err = refusal(capsys, finetune(setup, "plain"))
  assert "has no object masks (observation/object_masks)" in err
  assert f"controlvla masks --data-dir {setup / 'data'} --dataset plain --out plain_masks" in err
  err = refusal(capsys, finetune(setup, "three", "object_names=['a', 'b']"))
  assert "has masks of 3 objects; model.objects.num_objects=2" in err
  features = setup / "data" / "plain" / "1.0.1" / "features.json"
  spec = json.loads(features.read_text())
  steps = spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]
  del steps["features"]["action"]  # a dataset of another schema
  (setup / "data" / "other" / "1.0.1").mkdir(parents=True)
  for f in (setup / "data" / "plain" / "1.0.1").iterdir():
    (setup / "data" / "other" / "1.0.1" / f.name).write_bytes(f.read_bytes())
  (setup / "data" / "other" / "1.0.1" / "features.json").write_text(json.dumps(spec))
  err = refusal(capsys, finetune(setup, "other", "model.object_branch=False"))
  assert "is not in DROID's schema" in err and "steps/action (missing)" in err
  assert "controlvla convert" in err and "controlvla masks" in err
  assert not (setup / "run").exists()  # a refused start leaves no run directory


def test_finetune_refuses_object_names_mismatch(setup, capsys, no_training):
  err = refusal(capsys, finetune(setup, "masked", "object_names=['bowl', 'cube']"))
  assert "object_names ['bowl', 'cube'] are not the masks' objects" in err
  assert "masks of ['object 0', 'object 1'], in this order" in err
  err = refusal(capsys, finetune(setup, "masked", "object_names=['object 1', 'object 0']"))
  assert "(the same names in another order)" in err
  assert not (setup / "run").exists()


class Reached(Exception):
  pass


def test_finetune_accepts_the_masks_names(setup, monkeypatch):
  def train(*args, **kwargs):
    raise Reached

  monkeypatch.setattr(trainer, "train", train)
  with pytest.raises(Reached):  # every check passed: the trainer was called
    cli.main(finetune(setup, "masked", "object_names=['object 0', 'object 1']"))


def test_a_cut_short_config_json_is_named(setup, capsys, tmp_path, no_training):
  pre = tmp_path / "pre"
  pre.mkdir()
  text = (setup / "pretrain" / "config.json").read_text()
  (pre / "config.json").write_text(text[: len(text) // 2])
  argv = finetune(setup, "masked")
  argv[argv.index("--pretrained") + 1] = str(pre)
  err = refusal(capsys, argv)
  assert f"{pre / 'config.json'} is not valid JSON" in err and "cut short" in err
  err = refusal(capsys, ["serve", "--checkpoint", str(pre)])
  assert f"--checkpoint {pre}: {pre / 'config.json'} is not valid JSON" in err


def test_finetune_names_the_pretrainings_data_keys(setup, capsys, tmp_path, no_training):
  pre = tmp_path / "relative"
  (pre / "checkpoints" / "2").mkdir(parents=True)
  cfg = config_lib.get(
    "tiny", ["data.proprio=relative", "model.proprio_dim=16", "model.proprio_keys=[3,6,6,1]"]
  )
  record = {"phase": "pretrain", "config": config_lib.to_dict(cfg), "pretrained": None}
  (pre / "config.json").write_text(json.dumps(record))
  argv = finetune(setup, "masked", "object_names=['object 0', 'object 1']")
  argv[argv.index("--pretrained") + 1] = str(pre)
  err = refusal(capsys, argv)
  assert "proprio_dim=10, but the model has action_dim=10, proprio_dim=16" in err
  assert "the pre-training ran with data.proprio=relative: add --set data.proprio=relative" in err
