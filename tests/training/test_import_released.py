"""`controlvla import-released` end to end on a checkpoint the released workspace saved
(tests/fixtures/released_checkpoint.ckpt, scripts/make_released_parity.py): the run it writes
loads as any run does, and its policy, with the run's normalization statistics, reproduces the
released policy's `predict_action` on the same observation and noise."""

import pathlib
import re

import jax.numpy as jnp
import numpy as np
import pytest

from controlvla_jax import types
from controlvla_jax.cli import main
from controlvla_jax.commands import import_released
from controlvla_jax.errors import UserError
from controlvla_jax.models import policy as policy_lib
from controlvla_jax.training import checkpoints
from controlvla_jax.weights import released_policy

torch = pytest.importorskip("torch")

FIXTURES = pathlib.Path(__file__).resolve().parent.parent / "fixtures"
CKPT = FIXTURES / "released_checkpoint.ckpt"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
  out = tmp_path_factory.mktemp("imported")
  assert main(["import-released", str(CKPT), "--out", str(out), "--vision-heads", "2"]) == 0
  return out


def test_the_imported_run_acts_as_the_released_policy(run_dir):
  with np.load(FIXTURES / "released_parity.npz") as z:
    fx = {k: z[k] for k in z.files if k.startswith("policy/")}
  cfg, model, stats, step = checkpoints.load_policy(run_dir)
  exp, phase = checkpoints.read_run_config(run_dir)
  assert (
    step == 801 and phase == "finetune" and exp.task == "the task"
  )  # the cfg's language_condition
  assert cfg.denoiser.num_heads == 4 and cfg.proprio_keys == (3, 6, 6, 1)  # heads from the cfg
  keys = (
    "robot0_eef_pos",
    "robot0_eef_rot_axis_angle",
    "robot0_eef_rot_axis_angle_wrt_start",
    "robot0_gripper_width",
  )
  raw = np.concatenate([fx[f"policy/in/{k}"] for k in keys], -1)
  masks = fx["policy/in/masks"].astype(np.uint8)
  b = masks.shape[0]
  obs = types.Observation(
    image=jnp.asarray(fx["policy/in/pixels"]),
    proprio=jnp.asarray(stats.normalize_proprio(raw)),  # the server's own normalization code
    text_embedding=jnp.asarray(np.broadcast_to(fx["policy/in/text_feature"], (b, cfg.text_dim))),
    object_masks=jnp.asarray(np.stack([masks, masks], 1)),
  )
  memory, control = model.encode_observation(obs)
  x0 = policy_lib.sample_chunk(model.denoiser, memory, control, jnp.asarray(fx["policy/in/noise"]))
  action = stats.unnormalize_actions(np.asarray(x0))
  want = fx["policy/out/action"]
  assert np.abs(action - want).max() <= 1e-4 * np.abs(want).max()


def _resave(tmp_path, edit):
  state = {k: torch.from_numpy(v) for k, v in import_released.read_checkpoint(CKPT).state.items()}
  edit(state)
  path = tmp_path / "edited.ckpt"
  torch.save({"cfg": None, "state_dicts": {"model": state}, "pickles": {}}, path)
  return path


@pytest.mark.parametrize(
  "edit, names",
  [
    (lambda s: s.pop("model.head.bias"), r"missing \['model.head.bias'\]"),
    (
      lambda s: s.update({"model.decoder.layers.0.extra.weight": torch.zeros(3)}),
      r"unexpected \['model.decoder.layers.0.extra.weight'\]",
    ),
  ],
)
def test_a_missing_or_extra_tensor_is_refused_by_name(tmp_path, capsys, edit, names):
  path = _resave(tmp_path, edit)
  assert (
    main(["import-released", str(path), "--out", str(tmp_path / "run"), "--vision-heads", "2"]) == 2
  )
  assert re.search(names, capsys.readouterr().err)
  assert not (tmp_path / "run").exists()
  with pytest.raises(UserError, match=names):
    import_released.convert(import_released.read_checkpoint(path), vision_heads=2)


def test_the_config_comes_from_the_shapes():
  ckpt = import_released.read_checkpoint(CKPT)
  assert ckpt.which == "model" and ckpt.cfg["policy"]["n_head"] == 4
  cfg = released_policy.infer_config(ckpt.state, num_heads=4, vision_heads=2)
  assert cfg.memory_length == ckpt.state["model.cond_pos_emb"].shape[1]
