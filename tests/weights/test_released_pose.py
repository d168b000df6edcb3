"""Raw robot poses -> the imported released policy -> absolute targets, against the released code.

tests/fixtures/released_pose_parity.npz and released_pose_checkpoint.ckpt come from the released
code (scripts/make_released_pose_parity.py): absolute poses in axis-angle and an episode start ->
`get_real_umi_obs_dict_wcontrolobs` -> `predict_action` (timm's CLIP ViT, the object encoder, 16
DDIM steps from a fixed noise) -> eval_controlvla.py's decode to absolute pose targets; and the
training windows and normalizer of a moving episode. Our side takes the same raw poses through
the import (`controlvla import-released`), the serving chain (proprio from absolute poses +
`proprio_start`, normalization, the sampler from the same noise, the returned absolute targets)
and the pipeline's windows and statistics.
"""

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

from controlvla_jax import types
from controlvla_jax.cli import main
from controlvla_jax.data import actions, normalize, windows
from controlvla_jax.models import policy as policy_lib

torch = pytest.importorskip("torch")

FIXTURES = pathlib.Path(__file__).resolve().parent.parent / "fixtures"
KEYS = (  # the released proprio keys, in its encoder's (sorted) token order
  "robot0_eef_pos",
  "robot0_eef_rot_axis_angle",
  "robot0_eef_rot_axis_angle_wrt_start",
  "robot0_gripper_width",
)


@pytest.fixture(scope="module")
def fx():
  with np.load(FIXTURES / "released_pose_parity.npz") as z:
    return {k: z[k] for k in z.files}


def pose10(pos_Nx3, rotvec_Nx3, gripper_Nx1) -> np.ndarray:
  """What a robot sends per frame: xyz, the rot6d of its rotation matrix, the gripper."""
  rot = actions.matrix_to_rot6d(actions.rotvec_to_matrix(rotvec_Nx3))
  return np.concatenate([pos_Nx3, rot, gripper_Nx1], -1)


def homogeneous(target_Tx10) -> np.ndarray:
  """[T, 10] absolute targets (xyz, rot6d, gripper) -> [T, 4, 4]."""
  T = np.zeros((len(target_Tx10), 4, 4))
  T[:, :3, :3] = actions.rot6d_to_matrix(target_Tx10[:, 3:9])
  T[:, :3, 3], T[:, 3, 3] = target_Tx10[:, :3], 1.0
  return T


@pytest.fixture(scope="module")
def served(tmp_path_factory, fx):
  """(the imported run's serving policy, its model) from the released checkpoint, which holds a
  `model`, an `ema_model` and an optimizer as the released workspace saves them."""
  from controlvla_jax.serving.policy import ServingPolicy
  from controlvla_jax.training import checkpoints

  out = tmp_path_factory.mktemp("imported_pose")
  ckpt = FIXTURES / "released_pose_checkpoint.ckpt"
  assert main(["import-released", str(ckpt), "--out", str(out), "--vision-heads", "2"]) == 0
  cfg, model, stats, _ = checkpoints.load_policy(out)
  run, _ = checkpoints.read_run_config(out)
  feature = fx["pose/in/text_feature"][None]
  policy = ServingPolicy(
    cfg,
    model,
    stats,
    lambda texts: np.repeat(feature, len(texts), 0),
    crop_scale=1.0,  # the fixture's released encoder was built without its transforms
    proprio=run.data.proprio,
  )
  return policy, model


def observation(fx, b: int) -> dict:
  """Batch element b as a robot sends it: absolute poses, the episode's start pose."""
  i = "pose/in/"
  frames = pose10(
    fx[i + "robot0_eef_pos"][b],
    fx[i + "robot0_eef_rot_axis_angle"][b],
    fx[i + "robot0_gripper_width"][b],
  )
  start = fx[i + "episode_start_pose"][b]
  masks = (fx[i + "masks"][b] > 0.5).astype(np.uint8)
  return {
    "image": fx[i + "pixels"][b],
    "proprio": frames.astype(np.float32),
    "proprio_start": pose10(start[:3], start[3:], np.zeros(1)).astype(np.float32),
    "instruction": "the task",
    "object_masks": np.stack([masks, masks]),  # T_o frames; the current one is read
  }


def test_released_rotation_convention(fx, served):
  """A released +10 degree yaw stays +10 degrees: in the 6-D form, in the proprio the server
  computes from absolute poses, and in the targets it returns."""
  c = "convention/"
  rz10 = fx[c + "rz10/mat"]
  np.testing.assert_allclose(actions.matrix_to_rot6d(rz10), fx[c + "rz10/rot6d"], atol=1e-12)
  np.testing.assert_allclose(actions.rot6d_to_matrix(fx[c + "rz10/rot6d"]), rz10, atol=1e-12)
  yaw = np.degrees(actions.matrix_to_euler_xyz(actions.rot6d_to_matrix(fx[c + "rz10/rot6d"]))[2])
  assert yaw == pytest.approx(10.0)
  # An action holding Rz(+10 deg), decoded against a base pose as eval_controlvla.py does.
  base = fx[c + "base_pose"]
  target = actions.absolute_targets(
    pose10(base[:3], base[3:], np.zeros(1)), fx[c + "action"][None], "relative_10d"
  )
  np.testing.assert_allclose(homogeneous(target)[0], fx[c + "target_mat"], atol=1e-6)
  # Element 0: frame 1 = frame 0 rotated by +10 deg about its own z; the server's proprio of
  # frame 0 (seen from the current frame) is the released Rz(-10 deg), unnormalized as sent.
  policy, _ = served
  got = actions.model_proprio(
    observation(fx, 0)["proprio"], observation(fx, 0)["proprio_start"], "relative"
  )
  np.testing.assert_allclose(got[0, 3:9], fx["pose/obs/robot0_eef_rot_axis_angle"][0, 0], atol=1e-6)
  assert np.degrees(actions.matrix_to_euler_xyz(actions.rot6d_to_matrix(got[0, 3:9]))[2]) == (
    pytest.approx(-10.0, abs=1e-4)
  )
  assert policy.proprio == "relative"


def test_released_pose_parity(fx, served):
  """Raw poses -> targets within 1e-4 of the released code, element by element; the
  intermediate normalized proprio within 1e-5; and the import took the raw `model` (the one the
  released eval deploys), not the EMA."""
  assert str(fx["pose/weights"]) == "model"
  policy, model = served
  released_nobs = np.concatenate([fx[f"pose/nobs/{k}"] for k in KEYS], -1)  # [B, T_o, 16]
  for b in range(len(fx["pose/in/noise"])):
    prepared = policy.prepare(observation(fx, b))
    np.testing.assert_allclose(prepared.proprio, released_nobs[b], atol=1e-5)
    obs = types.Observation(  # the prepared request, as the sampler batches it
      image=jnp.asarray(prepared.image)[None],
      proprio=jnp.asarray(prepared.proprio, jnp.float32)[None],
      text_embedding=jnp.asarray(fx["pose/in/text_feature"])[None],
      object_masks=jnp.asarray(prepared.object_masks)[None],
    )
    memory, control = model.encode_observation(obs)
    x0 = policy_lib.sample_chunk(
      model.denoiser, memory, control, jnp.asarray(fx["pose/in/noise"][b : b + 1])
    )
    # the server's output transforms: unnormalize, compose with the query pose
    chunk, targets = policy.output_transforms(prepared, np.asarray(x0)[0])
    want = fx["pose/out/action_pred"][b]
    assert np.abs(chunk - want).max() <= 1e-4 * np.abs(want).max()
    assert np.abs(chunk - fx["pose/out/action_pred_ema"][b]).max() > 1e-2  # not the EMA's
    mats, want_mats = homogeneous(targets), fx["pose/out/target_mats"][b]
    scale = np.abs(want_mats[:, :3, 3]).max()
    assert np.abs(mats[:, :3, 3] - want_mats[:, :3, 3]).max() <= 1e-4 * scale
    assert np.abs(mats[:, :3, :3] - want_mats[:, :3, :3]).max() <= 1e-4
    np.testing.assert_allclose(targets[:, 9], fx["pose/out/targets"][b, :, 6], rtol=1e-4, atol=1e-6)


def test_released_windows_and_normalizer(fx):
  """The training side on the released synthetic episode: our windows (relative proprio with the
  episode's start + the same per-window noise, relative actions) equal the released dataset's,
  and min-max statistics pooled over their T_o frames give the released normalizer."""
  s = "stats/"
  pose6 = fx[s + "in/pose"]  # pos + axis-angle, as the released dataset stores them
  euler = actions.matrix_to_euler_xyz(actions.rotvec_to_matrix(pose6[:, 3:]))
  cart = np.concatenate([pose6[:, :3], euler], -1)  # DROID's layout of the same poses
  ep = {
    "pose": cart,
    "target": cart,  # the released actions are the recorded poses of the steps ahead
    "gripper": fx[s + "in/gripper"],
    "action": np.concatenate([cart, fx[s + "in/gripper"]], -1),
  }
  current = fx[s + "in/current"]
  noise = np.zeros((len(cart), 6))
  noise[current] = fx[s + "in/start_noise"]
  w = windows.make_windows(
    ep,
    obs_horizon=2,
    action_horizon=16,
    action_space="relative_10d",
    proprio="relative",
    start_noise=noise,
  )
  ours = w["proprio"][current]
  released = np.concatenate([fx[f"{s}windows/{k}"] for k in KEYS], -1)
  np.testing.assert_allclose(ours, released, atol=2e-6)
  np.testing.assert_allclose(w["actions"][current], fx[s + "windows/action"], atol=2e-6)
  assert not w["action_is_pad"][current].any()
  proprio = normalize.Stats.from_samples(ours.reshape(-1, 16).astype(np.float64))
  acts = normalize.Stats.from_samples(w["actions"][current].reshape(-1, 10).astype(np.float64))
  stats = normalize.NormStats(acts, proprio, "relative_10d", "minmax")
  x_p, x_a = released.reshape(-1, 16), fx[s + "windows/action"].reshape(-1, 10)
  parts = zip(KEYS, ((0, 3), (3, 9), (9, 15), (15, 16)), strict=True)
  want_p = np.concatenate(
    [
      x_p[:, a:b] * fx[f"{s}normalizer/{k}/scale"] + fx[f"{s}normalizer/{k}/offset"]
      for k, (a, b) in parts
    ],
    -1,
  )
  np.testing.assert_allclose(stats.normalize_proprio(x_p), want_p, atol=1e-5)
  want_a = x_a * fx[s + "normalizer/action/scale"] + fx[s + "normalizer/action/offset"]
  np.testing.assert_allclose(stats.normalize_actions(x_a), want_a, atol=1e-5)


def test_released_pretraining_policy_imports_and_starts_a_finetune(tmp_path, fx):
  """The released pre-training class (DiffusionTransformerTimmPolicy, no object branch) imports
  as a pre-training run that reproduces its predict_action; the model `finetune --pretrained`
  builds from that run (its weights merged in, the object branch from init at zero) acts the
  same at step 0, masks or not."""
  import dataclasses

  import jax
  from flax import nnx

  from controlvla_jax import config as config_lib
  from controlvla_jax.models import config as mc
  from controlvla_jax.models.policy import OBJECT_BRANCH_PATTERN
  from controlvla_jax.training import checkpoints, merge, preflight

  ckpt = FIXTURES / "released_pretrain_checkpoint.ckpt"
  assert main(["import-released", str(ckpt), "--out", str(tmp_path), "--vision-heads", "2"]) == 0
  cfg, model, stats, _ = checkpoints.load_policy(tmp_path)
  exp, phase = checkpoints.read_run_config(tmp_path)
  assert phase == "pretrain" and not cfg.object_branch and str(fx["pretrain/weights"]) == "model"
  want = fx["pretrain/out/action_pred"]
  ft = preflight.finetune_model(
    config_lib.ExperimentConfig(
      model=dataclasses.replace(cfg, object_branch=True, objects=mc.ObjectEncoderConfig(1))
    ),
    str(tmp_path),
  )
  branch = policy_lib.create(ft.model.with_object_branch(True), jax.random.key(1))
  merged, from_init = merge.merge_pretrained(
    nnx.state(branch, nnx.Param), nnx.state(model, nnx.Param), OBJECT_BRANCH_PATTERN
  )
  nnx.update(branch, merged)
  assert from_init and all(OBJECT_BRANCH_PATTERN.search(p) for p in from_init)
  for b in range(len(want)):
    o = observation(fx, b)
    proprio = stats.normalize_proprio(
      actions.model_proprio(o["proprio"], o["proprio_start"], "relative")
    )
    for net, masks in ((model, None), (branch, o["object_masks"])):
      obs = types.Observation(
        image=jnp.asarray(o["image"])[None],
        proprio=jnp.asarray(proprio, jnp.float32)[None],
        text_embedding=jnp.asarray(fx["pose/in/text_feature"])[None],
        object_masks=None if masks is None else jnp.asarray(masks)[None],
      )
      memory, control = net.encode_observation(obs)
      x0 = policy_lib.sample_chunk(
        net.denoiser, memory, control, jnp.asarray(fx["pose/in/noise"][b : b + 1])
      )
      chunk = stats.unnormalize_actions(np.asarray(x0)[0])
      assert np.abs(chunk - want[b]).max() <= 1e-4 * np.abs(want[b]).max()
