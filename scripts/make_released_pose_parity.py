"""Writes tests/fixtures/released_pose_parity.npz: the released ControlVLA code from raw robot poses
to absolute pose targets, and the checkpoints it was made with.

Every step is the released code (github ControlVLA/ControlVLA at 31b2ad8), imported from an
extracted tree as scripts/make_released_parity.py does (its helpers are reused: the real timm
0.9.7 CLIP ViT with exact GELU at width 32, depth 1, 2 heads, 32 px; the stand-in text feature;
the released DDIM settings; the workspace's save_checkpoint). B = 3 robots' observations:

1. Raw absolute poses as eval_controlvla.py's observation window holds them: per element T_o = 2
   frames, oldest first, the last one is the current frame; robot0_eef_pos [3] (m),
   robot0_eef_rot_axis_angle [3] (absolute axis-angle, rad), robot0_gripper_width [1] (m); an
   episode start pose [6] = pos + axis-angle. Element 0: frame 1 = frame 0 @ [Rz(+10 deg) |
   (0.01, -0.004, 0.003)], a pure +10 deg yaw about the tool's own z axis, start rotation the
   identity. Elements 1 and 2: absolute roll/pitch/yaw of tens of degrees (35, -25, 60 and
   -40, 30, -120 deg, scipy 'xyz'), a few degrees about every axis between frames.
2. umi/real_world/real_inference_util.get_real_umi_obs_dict_wcontrolobs, per element, with
   obs_pose_repr='relative' and episode_start_pose=[start] (what eval_controlvla.py calls):
   robot0_eef_pos / robot0_eef_rot_axis_angle become the pose relative to the current frame,
   inv(T_current) @ T_frame, as pos [3] + rot6d [6]; robot0_eef_rot_axis_angle_wrt_start is the
   rot6d of inv(T_start) @ T_frame; robot0_gripper_width passes through unchanged. rot6d is
   umi/common/pose_util.mat_to_rot6d: the first two ROWS of R, R[0, :] then R[1, :].
3. predict_action of DiffusionTransformerTimmKVControlPolicy (1 decoder layer, 4 heads, width
   32, one object on 32 px masks, the control branch live) with tensors made from those float64
   arrays as eval_controlvla.py makes them (the normalizer casts them to float32), the masks as
   float64, 16 DDIM steps from the initial sample pose/in/noise (torch.manual_seed(123), then
   predict_action's first torch.randn is that sample). `action_pred`: unnormalized, relative.
4. eval_controlvla.py's own get_real_umi_action (that file cannot be imported: it has
   placeholders for the robot), as the same released functions in the same order:
   pose10d_to_mat(action[..., :9]) (Gram-Schmidt on the two rows: b1 = a1/|a1|,
   b2 = normalized a2 - (b1.a2) b1, b3 = b1 x b2, stacked as rows),
   convert_pose_mat_rep(., base_pose_mat=T_current, pose_rep='relative', backward=True) =
   T_current @ A, mat_to_pose (pos + scipy as_rotvec); the gripper action[..., 9] passes through
   as the target width. (real_inference_util's own get_real_umi_action would instead map the
   gripper through the Franka normalize_gripper_width; eval_controlvla.py does not.)

The normalizer is ControlUmiDataset.get_normalizer over a synthetic 64-frame moving episode
(stats/in/*): every full window (obs frames c-1, c; actions c..c+15; c = 1..48) goes through
__getitem__'s steps (relative to the current frame; rotation w.r.t. the episode's first pose
+ N(0, 0.05) on all six components, one draw per window; actions relative to the current
frame, gripper appended), as float32; each key is pooled over all windows x frames (B*T, D):
range to [-1, 1] for robot0_eef_pos, robot0_gripper_width, action[:3] and action[9]; identity
for the rotations and action[3:9]; image identity for the frame and the masks. The policy's
weights are seeded, then one AdamW step (the policy's own get_optimizer, the released
fine-tune lr 1e-4 / 3e-5, weight decay 1e-6, betas 0.95/0.999) on three training windows in
train mode; the outputs come from these raw `model` weights. The saved `ema_model` is that
model with every parameter moved by N(0, 0.05^2) (buffers kept), and its outputs differ.

Checkpoints, saved as BaseWorkspace.save_checkpoint does (torch.save with dill; payload keys
cfg, state_dicts, pickles = {_output_dir, global_step, epoch}):
- tests/fixtures/released_pose_checkpoint.ckpt: state_dicts = {model, ema_model, optimizer}
  (the fine-tune workspace's order; it keeps its optimizer when training.resume=True, as the
  released run script sets); cfg.name kvcontrol_finetune_umi_diffusion_transformer_timm.
  eval_controlvla.py deploys state_dicts['model'].
- tests/fixtures/released_pretrain_checkpoint.ckpt: the pre-training class
  DiffusionTransformerTimmPolicy (no object encoder, no control branch; otherwise the same
  sizes, its own seeded weights, one AdamW step at the pre-training lr 3e-4 / 3e-5), with a
  perturbed ema_model and the optimizer (the pre-training workspace always keeps it);
  cfg.name pretrain_droid_diffusion_transformer_timm.

released_pose_parity.npz (B = 3, T_o = 2, 16 action steps; positions in m, angles in rad):

pose/in/robot0_eef_pos: [3, 2, 3] f64
    absolute tool positions, frames oldest first ([:, -1] is current)
pose/in/robot0_eef_rot_axis_angle: [3, 2, 3] f64
    absolute tool rotations, axis-angle
pose/in/robot0_gripper_width: [3, 2, 1] f64
    gripper width (m)
pose/in/episode_start_pose: [3, 6] f64
    episode start pose, pos + axis-angle (no noise at serving)
pose/in/pixels: [3, 2, 32, 32, 3] uint8
    camera frames; the pipeline gets them as float32 x / 255 (HWC)
pose/in/masks: [3, 1, 32, 32] f64
    current-frame object masks [B, object, H, W], 0/1; element 2 empty
pose/in/text_feature: [24] f32
    the stand-in text feature
pose/in/noise: [3, 16, 10] f32
    initial DDIM sample (normalized action space)
pose/obs/robot0_eef_pos: [3, 2, 3] f64
    released obs: position relative to the current frame (frame 1 is 0)
pose/obs/robot0_eef_rot_axis_angle: [3, 2, 6] f64
    released obs: rot6d (rows) relative to the current frame (frame 1 is 1,0,0,0,1,0)
pose/obs/robot0_eef_rot_axis_angle_wrt_start: [3, 2, 6] f64
    released obs: rot6d (rows) of inv(T_start) @ T_frame
pose/obs/robot0_gripper_width: [3, 2, 1] f64
    released obs: the raw width
pose/nobs/<same 4 keys>: as pose/obs, f32
    the same after the policy's normalizer
pose/out/action_pred: [3, 16, 10] f32
    predict_action()["action_pred"] of `model`: pos 3 + rot6d 6 + gripper 1, relative to the current
    frame, unnormalized
pose/out/action_pred_ema: [3, 16, 10] f32
    the same from `ema_model` (same noise): what picking the wrong weights gives
pose/out/targets: [3, 16, 7] f64
    absolute targets: pos 3 + axis-angle 3 + gripper width 1
pose/out/target_mats: [3, 16, 4, 4] f64
    the same targets as homogeneous matrices T_current @ pose10d_to_mat(action)
pose/weights: () str
    "model": the state dict that produced pose/out/*
pretrain/out/action_pred: [3, 16, 10] f32
    the pre-training checkpoint's `model`, predict_action on the same obs and noise
pretrain/out/targets: [3, 16, 7] f64
    its absolute targets, decoded as above
pretrain/weights: () str
    "model"
stats/in/pose: [64, 6] f64
    the synthetic episode's absolute poses (pos + axis-angle)
stats/in/gripper: [64, 1] f64
    its gripper widths
stats/in/current: [48] int64
    each window's current frame c (obs c-1, c; actions c..c+15)
stats/in/start_noise: [48, 6] f64
    the N(0, 0.05) added to the start pose (stats/in/pose[0]) per window
stats/windows/<key>: [48, 2, D] f32
    the windows' obs as the dataset gives them, for the 4 obs keys (D = 3, 6, 6, 1)
stats/windows/action: [48, 16, 10] f32
    the windows' relative actions (pos, rot6d, gripper)
stats/normalizer/<key>/scale, .../offset: [D] f32
    the resulting normalizer: normalized = x * scale + offset (keys: action and the 4 obs keys)
convention/rz10/rotvec: [3] f64
    (0, 0, 10 deg)
convention/rz10/mat: [3, 3] f64
    pose_to_mat's rotation: Rz(+10 deg)
convention/rz10/rot6d: [6] f64
    mat_to_rot6d(Rz(+10 deg)) = (0.984808, -0.173648, 0, 0.173648, 0.984808, 0)
convention/rz10/decoded_mat: [4, 4] f64
    pose10d_to_mat((0, 0, 0) + that rot6d)
convention/rz10/decoded_rotvec: [3] f64
    mat_to_pose of it: (0, 0, +0.174533)
convention/base_pose: [6] f64
    a current pose (pos + axis-angle)
convention/action: [10] f64
    a relative action holding Rz(+10 deg): pos (0.01, 0, -0.02), rot6d above, gripper 0.04
convention/target_mat, convention/target: [4, 4], [7] f64
    its decode: T_base @ [Rz(+10 deg) pos] and pos + axis-angle + gripper

The policy reads the obs keys in sorted order (TransformerObsEncoder sorts them):
robot0_eef_pos, robot0_eef_rot_axis_angle, robot0_eef_rot_axis_angle_wrt_start,
robot0_gripper_width, one token per key and frame after the image tokens of both frames; the
text token follows, the denoiser appends the time token.

In the released obs of element 0, frame 0's rot6d is that of Rz(-10 deg):
(0.984808, 0.173648, 0, -0.173648, 0.984808, 0). The sampled rotations are far from
orthonormal and some targets turn by up to ~177 deg, where axis-angle is ill-conditioned:
compare target_mats first.
"""

from __future__ import annotations

import argparse
import copy
import pathlib
import sys
import types

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import make_released_parity as rp  # noqa: E402  (the shared helpers; not a package)

FIXTURES = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures"
KV_CHECKPOINT = FIXTURES / "released_pose_checkpoint.ckpt"
PRETRAIN_CHECKPOINT = FIXTURES / "released_pretrain_checkpoint.ckpt"
B, T_O, T_A = 3, 2, rp.ACTION_HORIZON
LAYERS, OBJECTS = 1, 1  # one decoder layer and one object keep each checkpoint near 1 MB
OBJ_KEY, RGB_KEY = "camera0_rgb_narrow_objs", "camera0_rgb_narrow"
TEXT = "the task"
FINETUNE_OPT = dict(lr=1e-4, weight_decay=1e-6, obs_encoder_lr=3e-5, obs_encoder_weight_decay=1e-6)
PRETRAIN_OPT = dict(lr=3e-4, weight_decay=1e-6, obs_encoder_lr=3e-5, obs_encoder_weight_decay=1e-6)


def stub_robot_packages() -> None:
  """real_inference_util.py imports franka_deoxys_controller (deoxys, shared memory) only for
  normalize_gripper_width, which the path eval_controlvla.py takes never calls."""

  def normalize_gripper_width(width):
    raise NotImplementedError("the released eval script passes the gripper width through")

  mod = types.ModuleType("umi.real_world.franka_deoxys_controller")
  mod.normalize_gripper_width = normalize_gripper_width
  sys.modules[mod.__name__] = mod


def shape_meta(objects: bool) -> dict:
  """umi_control_finetune.yaml's shape_meta at the fixture's size (its key order kept)."""
  low = lambda d: {"shape": [d], "horizon": T_O, "type": "low_dim"}
  meta = {
    "obs": {
      RGB_KEY: {"shape": [3, rp.IMAGE, rp.IMAGE], "horizon": T_O, "type": "rgb"},
      "robot0_eef_pos": low(3),
      "robot0_eef_rot_axis_angle": {**low(6), "raw_shape": [3], "rotation_rep": "rotation_6d"},
      "robot0_gripper_width": low(1),
      "robot0_eef_rot_axis_angle_wrt_start": {**low(6), "raw_shape": [3]},
    },
    "action": {"shape": [rp.ACTION_DIM], "horizon": T_A, "rotation_rep": "rotation_6d"},
  }
  if objects:
    meta["control_obs"] = {
      OBJ_KEY: {
        "shape": [rp.IMAGE, rp.IMAGE],
        "num_objs": OBJECTS,
        "horizon": 1,
        "type": "rgb",
        "positional_embedding": "sine",
        "local_feature": "graycnn",
      }
    }
  return meta


def euler_pose(pos, xyz_deg) -> np.ndarray:
  """[6] pos + axis-angle of the rotation Rz(z) Ry(y) Rx(x) (scipy's extrinsic 'xyz')."""
  from scipy.spatial.transform import Rotation

  return np.concatenate([pos, Rotation.from_euler("xyz", xyz_deg, degrees=True).as_rotvec()])


def then_in_tool_frame(pose, dpos, xyz_deg) -> np.ndarray:
  """pose @ euler_pose(dpos, xyz_deg): a motion expressed in the tool frame of `pose`."""
  from umi.common.pose_util import mat_to_pose, pose_to_mat

  return mat_to_pose(pose_to_mat(pose) @ pose_to_mat(euler_pose(dpos, xyz_deg)))


def raw_poses() -> dict:
  """Absolute poses as the released robot side holds them: [B, T_o, .], oldest frame first."""
  b0 = euler_pose([0.45, -0.02, 0.30], [5, -3, 8])
  b1 = euler_pose([0.38, 0.12, 0.22], [35, -25, 60])
  b2 = euler_pose([0.52, -0.15, 0.18], [-40, 30, -120])
  frames = np.stack(
    [
      [b0, then_in_tool_frame(b0, [0.01, -0.004, 0.003], [0, 0, 10])],  # a pure +10 deg yaw
      [b1, then_in_tool_frame(b1, [0.008, -0.003, -0.006], [3, 5, -8])],
      [b2, then_in_tool_frame(b2, [-0.006, -0.002, 0.008], [-4, -3, 8])],
    ]
  )
  start = np.stack(
    [
      euler_pose([0.40, 0.00, 0.35], [0, 0, 0]),
      euler_pose([0.35, 0.05, 0.30], [20, -10, 45]),
      euler_pose([0.55, -0.10, 0.25], [-30, 20, -100]),
    ]
  )
  gripper = np.array([[0.080, 0.078], [0.050, 0.040], [0.020, 0.021]])[..., None]
  return {
    "robot0_eef_pos": frames[..., :3],
    "robot0_eef_rot_axis_angle": frames[..., 3:],
    "robot0_gripper_width": gripper,
    "episode_start_pose": start,
  }


def released_obs(raw: dict, rgb: np.ndarray) -> dict:
  """get_real_umi_obs_dict_wcontrolobs per batch element, as eval_controlvla.py calls it
  (obs_pose_repr='relative', the episode start pose); low-dims stacked to [B, T_o, D]."""
  from umi.real_world.real_inference_util import get_real_umi_obs_dict_wcontrolobs

  out = []
  for b in range(B):
    env_obs = {k: raw[k][b] for k in ("robot0_eef_pos", "robot0_eef_rot_axis_angle")}
    env_obs.update(robot0_gripper_width=raw["robot0_gripper_width"][b], camera0_rgb=rgb[b].copy())
    obs, control = get_real_umi_obs_dict_wcontrolobs(
      env_obs=env_obs,
      shape_meta=shape_meta(objects=True),
      obs_pose_repr="relative",
      episode_start_pose=[raw["episode_start_pose"][b]],
    )
    assert control == {}  # the masks come from SAM2 in eval_controlvla.py
    out.append(obs)
  return {k: np.stack([o[k] for o in out]) for k in out[0]}


def trajectory(n: int = 64) -> dict:
  """A synthetic moving episode of absolute poses and gripper widths, one step per frame."""
  t = np.arange(n, dtype=np.float64)
  pos = np.stack(
    [
      0.45 + 0.15 * np.sin(0.12 * t),
      0.12 * np.sin(0.09 * t + 1.0),
      0.25 + 0.08 * np.sin(0.15 * t + 2.0),
    ],
    -1,
  )  # up to ~2 cm a frame on every axis
  eul = np.stack([10 * np.sin(0.05 * t), -15 * np.sin(0.08 * t), 40 * np.sin(0.06 * t)], -1)
  poses = np.stack([euler_pose(p, e) for p, e in zip(pos, eul, strict=True)])
  gripper = (0.05 + 0.03 * np.cos(0.1 * t))[:, None]
  return {"pose": poses, "gripper": gripper}


def training_windows(traj: dict, rng: np.random.Generator) -> dict:
  """Every full window (obs frames t-1, t; actions t..t+15) through the steps of
  ControlUmiDataset.__getitem__: relative to the current frame, rotation w.r.t. the episode start
  + N(0, 0.05) on its six components, actions relative to the current frame. float32 like the
  dataset's tensors; [W, T, D] per key."""
  from diffusion_policy.common.pose_repr_util import convert_pose_mat_rep
  from umi.common.pose_util import mat_to_pose10d, pose_to_mat

  n = len(traj["pose"])
  cur = np.arange(T_O - 1, n - T_A + 1)
  noise = rng.normal(scale=0.05, size=(len(cur), 6))
  keys = ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_eef_rot_axis_angle_wrt_start")
  out = {k: [] for k in (*keys, "robot0_gripper_width", "action")}
  for w, c in enumerate(cur):
    mats = pose_to_mat(traj["pose"][c - T_O + 1 : c + 1])
    start = pose_to_mat(traj["pose"][0] + noise[w])
    rel = mat_to_pose10d(convert_pose_mat_rep(mats, mats[-1], "relative", backward=False))
    wrt = mat_to_pose10d(convert_pose_mat_rep(mats, start, "relative", backward=False))
    act_mats = pose_to_mat(traj["pose"][c : c + T_A])
    act = mat_to_pose10d(convert_pose_mat_rep(act_mats, mats[-1], "relative", backward=False))
    out["robot0_eef_pos"].append(rel[:, :3])
    out["robot0_eef_rot_axis_angle"].append(rel[:, 3:])
    out["robot0_eef_rot_axis_angle_wrt_start"].append(wrt[:, 3:])
    out["robot0_gripper_width"].append(traj["gripper"][c - T_O + 1 : c + 1])
    out["action"].append(np.concatenate([act, traj["gripper"][c : c + T_A]], -1))
  windows = {k: np.stack(v).astype(np.float32) for k, v in out.items()}
  return {**windows, "current": cur, "start_noise": noise}


def pooled_normalizer(windows: dict, objects: bool):
  """ControlUmiDataset.get_normalizer: every key pooled over windows x frames (B*T, D); range
  for positions and the gripper, identity for rotations; the action likewise over all 16 steps;
  image identity for the frame and the masks (get_updated_normalizer)."""
  from diffusion_policy.common import normalize_util as nu
  from diffusion_policy.model.common.normalizer import LinearNormalizer

  flat = lambda x: x.reshape(-1, x.shape[-1])
  stats = lambda x: nu.array_to_stats(flat(x))
  norm = LinearNormalizer()
  act = windows["action"]
  norm["action"] = nu.concatenate_normalizer(
    [
      nu.get_range_normalizer_from_stat(stats(act[..., :3])),
      nu.get_identity_normalizer_from_stat(stats(act[..., 3:9])),
      nu.get_range_normalizer_from_stat(stats(act[..., 9:])),
    ]
  )
  for key in ("robot0_eef_pos", "robot0_gripper_width"):
    norm[key] = nu.get_range_normalizer_from_stat(stats(windows[key]))
  for key in ("robot0_eef_rot_axis_angle", "robot0_eef_rot_axis_angle_wrt_start"):
    norm[key] = nu.get_identity_normalizer_from_stat(stats(windows[key]))
  norm[RGB_KEY] = nu.get_image_identity_normalizer()
  if objects:
    norm[OBJ_KEY] = nu.get_image_identity_normalizer()
  return norm


def build_policy(objects: bool, text_feature: torch.Tensor, seed: int):
  """The fine-tune class (DiffusionTransformerTimmKVControlPolicy) or, without objects, the
  pre-training class (DiffusionTransformerTimmPolicy), with seeded weights."""
  meta = shape_meta(objects)
  common = dict(
    shape_meta=meta,
    noise_scheduler=rp.released_ddim(),
    obs_encoder=rp.obs_encoder(meta),
    text_encoder=rp.StandInTextEncoder(text_feature.clone()),
    num_inference_steps=16,
    n_layer=LAYERS,
    n_head=rp.HEADS,
    n_emb=rp.WIDTH,
  )
  if objects:
    from diffusion_policy.model.vision.oc_obs_encoder import OCObsEncoder
    from diffusion_policy.policy.diffusion_transformer_timm_kvcontrol_policy import (
      DiffusionTransformerTimmKVControlPolicy,
    )

    control = OCObsEncoder(shape_meta=meta, n_emb=rp.WIDTH)
    policy = DiffusionTransformerTimmKVControlPolicy(
      **common, control_obs_encoder=control, zeroinit_control=False
    )
  else:
    from diffusion_policy.policy.diffusion_transformer_timm_policy import (
      DiffusionTransformerTimmPolicy,
    )

    policy = DiffusionTransformerTimmPolicy(**common)
  rp.randomize(policy, seed=seed)
  return policy


def one_training_step(policy, windows: dict, opt_cfg: dict, g: torch.Generator, objects: bool):
  """The released workspace's optimizer (policy.get_optimizer: AdamW, betas 0.95/0.999) after
  one compute_loss step on a batch of training windows, in train mode. Returns the optimizer."""
  optimizer = policy.get_optimizer(**opt_cfg, betas=(0.95, 0.999))
  idx = np.array([0, 17, 33])
  obs = {k: torch.from_numpy(windows[k][idx]) for k in windows if k.startswith("robot0")}
  obs[RGB_KEY] = torch.rand(len(idx), T_O, 3, rp.IMAGE, rp.IMAGE, generator=g)
  batch = {"obs": obs, "action": torch.from_numpy(windows["action"][idx]), "text": [TEXT] * 3}
  if objects:
    masks = (torch.rand(len(idx), OBJECTS, rp.IMAGE, rp.IMAGE, generator=g) > 0.7).float()
    batch["control_obs"] = {OBJ_KEY: masks}
  policy.train()
  torch.manual_seed(7)  # compute_loss draws its noise and timesteps from the global generator
  policy.compute_loss(batch).backward()
  optimizer.step()
  optimizer.zero_grad()
  policy.eval()
  return optimizer


def perturbed_copy(policy, seed: int):
  """A stand-in EMA: the same module with every parameter moved by N(0, 0.05) (buffers, e.g. the
  normalizer and BatchNorm statistics, kept), so an importer that takes it shows."""
  ema = copy.deepcopy(policy)
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for p in ema.parameters():
      p.add_(0.05 * torch.randn(p.shape, generator=g))
  return ema


def predict(policy, obs: dict, masks: np.ndarray | None, noise: torch.Tensor) -> np.ndarray:
  """predict_action as eval_controlvla.py calls it (tensors straight from the float64 arrays),
  with `noise` as the initial sample: the first draw of the global generator after the seed."""
  obs_t = {k: torch.from_numpy(v) for k, v in obs.items()}
  kwargs = {} if masks is None else {"control_obs_dict": {OBJ_KEY: torch.from_numpy(masks)}}
  torch.manual_seed(123)
  assert torch.equal(torch.randn(noise.shape), noise)
  torch.manual_seed(123)
  with torch.inference_mode():
    action = policy.predict_action(obs_t, text=[TEXT] * B, **kwargs)["action_pred"]
  return action.numpy()


def decode(action_pred: np.ndarray, raw: dict) -> tuple[np.ndarray, np.ndarray]:
  """eval_controlvla.py's get_real_umi_action (relative) per batch element, through the same
  released functions in the same order: pose10d_to_mat, convert_pose_mat_rep(backward=True)
  against the current (last) frame's pose, mat_to_pose; the gripper passed through."""
  from diffusion_policy.common.pose_repr_util import convert_pose_mat_rep
  from umi.common.pose_util import mat_to_pose, pose10d_to_mat, pose_to_mat

  targets, mats = [], []
  for b in range(B):
    base = pose_to_mat(
      np.concatenate([raw["robot0_eef_pos"][b][-1], raw["robot0_eef_rot_axis_angle"][b][-1]])
    )
    mat = convert_pose_mat_rep(
      pose10d_to_mat(action_pred[b, :, :9]), base_pose_mat=base, pose_rep="relative", backward=True
    )
    targets.append(np.concatenate([mat_to_pose(mat), action_pred[b, :, 9:10]], -1))
    mats.append(mat)
  return np.stack(targets), np.stack(mats)


def convention_case() -> dict:
  """Rz(+10 deg) through the released rotation helpers, and an action holding it decoded
  against a base pose."""
  from diffusion_policy.common.pose_repr_util import convert_pose_mat_rep
  from umi.common.pose_util import mat_to_pose, mat_to_rot6d, pose10d_to_mat, pose_to_mat

  rotvec = np.array([0.0, 0.0, np.deg2rad(10.0)])
  mat = pose_to_mat(np.concatenate([np.zeros(3), rotvec]))
  rot6d = mat_to_rot6d(mat[:3, :3])
  decoded = pose10d_to_mat(np.concatenate([np.zeros(3), rot6d]))
  base = euler_pose([0.45, -0.02, 0.30], [35, -25, 60])
  action = np.concatenate([[0.01, 0.0, -0.02], rot6d, [0.04]])
  target_mat = convert_pose_mat_rep(
    pose10d_to_mat(action[:9]), base_pose_mat=pose_to_mat(base), pose_rep="relative", backward=True
  )
  return {
    "convention/rz10/rotvec": rotvec,
    "convention/rz10/mat": mat[:3, :3],
    "convention/rz10/rot6d": rot6d,
    "convention/rz10/decoded_mat": decoded,
    "convention/rz10/decoded_rotvec": mat_to_pose(decoded)[3:],
    "convention/base_pose": base,
    "convention/action": action,
    "convention/target_mat": target_mat,
    "convention/target": np.concatenate([mat_to_pose(target_mat), action[9:]]),
  }


def normalizer_arrays(norm, prefix: str) -> dict:
  out = {}
  for key in ("action", *sorted(k for k in norm.params_dict if k.startswith("robot0"))):
    params = norm[key].params_dict
    out[f"{prefix}/{key}/scale"] = params["scale"].detach().numpy()
    out[f"{prefix}/{key}/offset"] = params["offset"].detach().numpy()
  return out


def finetune_case(windows, obs, masks, noise, raw, text_feature, g) -> dict:
  """The fine-tune policy: outputs of `model` and of the perturbed `ema_model`, the decoded
  targets; saved with both and the optimizer."""
  kv = build_policy(True, text_feature, seed=60)
  kv.set_normalizer(pooled_normalizer(windows, objects=True))
  optimizer = one_training_step(kv, windows, FINETUNE_OPT, g, objects=True)
  ema = perturbed_copy(kv, seed=61)
  action_pred = predict(kv, obs, masks, noise)
  action_pred_ema = predict(ema, obs, masks, noise)
  assert np.abs(action_pred - action_pred_ema).max() > 0.05 * np.abs(action_pred).max()
  targets, target_mats = decode(action_pred, raw)
  rp.save_like_the_workspace(kv, KV_CHECKPOINT, ema_model=ema, optimizer=optimizer, n_layer=LAYERS)
  nobs = kv.normalizer.normalize({k: torch.from_numpy(v) for k, v in obs.items()})
  out = {f"pose/nobs/{k}": v.numpy() for k, v in nobs.items() if k.startswith("robot0")}
  out.update(normalizer_arrays(kv.normalizer, "stats/normalizer"))
  return {
    **out,
    "pose/out/action_pred": action_pred,
    "pose/out/action_pred_ema": action_pred_ema,
    "pose/out/targets": targets,
    "pose/out/target_mats": target_mats,
    "pose/weights": np.array("model"),
  }


def pretrain_case(windows, obs, noise, raw, text_feature, g) -> dict:
  """The pre-training policy on the same observations and noise, saved like its workspace."""
  pre = build_policy(False, text_feature, seed=70)
  pre.set_normalizer(pooled_normalizer(windows, objects=False))
  optimizer = one_training_step(pre, windows, PRETRAIN_OPT, g, objects=False)
  ema = perturbed_copy(pre, seed=71)
  action_pred = predict(pre, obs, None, noise)
  rp.save_like_the_workspace(
    pre,
    PRETRAIN_CHECKPOINT,
    ema_model=ema,
    optimizer=optimizer,
    name="pretrain_droid_diffusion_transformer_timm",
    global_step=120000,
    epoch=2,
    n_layer=LAYERS,
  )
  return {
    "pretrain/out/action_pred": action_pred,
    "pretrain/out/targets": decode(action_pred, raw)[0],
    "pretrain/weights": np.array("model"),
  }


def pose_case() -> dict:
  g = torch.Generator().manual_seed(8)
  text_feature = torch.randn(rp.TEXT_DIM, generator=g)
  traj = trajectory()
  windows = training_windows(traj, np.random.default_rng(8))
  raw = raw_poses()
  pixels = torch.randint(0, 256, (B, T_O, rp.IMAGE, rp.IMAGE, 3), generator=g, dtype=torch.uint8)
  rgb = pixels.numpy().astype(np.float32) / 255.0  # eval_controlvla.py's camera frame
  obs = released_obs(raw, rgb)
  masks = np.zeros((B, OBJECTS, rp.IMAGE, rp.IMAGE), np.float64)
  masks[0, 0, 3:20, 5:30], masks[1, 0, 10:12, 4:9] = 1, 1  # masks[2] is empty
  torch.manual_seed(123)
  noise = torch.randn(B, T_A, rp.ACTION_DIM)
  out = {
    **{f"pose/in/{k}": v for k, v in raw.items()},
    "pose/in/pixels": pixels.numpy(),
    "pose/in/masks": masks,
    "pose/in/text_feature": text_feature.numpy(),
    "pose/in/noise": noise.numpy(),
    **{f"pose/obs/{k}": v for k, v in obs.items() if k.startswith("robot0")},
    "stats/in/pose": traj["pose"],
    "stats/in/gripper": traj["gripper"],
    "stats/in/current": windows["current"],
    "stats/in/start_noise": windows["start_noise"],
    **{f"stats/windows/{k}": v for k, v in windows.items() if k.startswith(("robot0", "action"))},
  }
  out.update(finetune_case(windows, obs, masks, noise, raw, text_feature, g))
  out.update(pretrain_case(windows, obs, noise, raw, text_feature, g))
  return out


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument(
    "released_root",
    type=pathlib.Path,
    help="an extracted tree of the released repository (holds diffusion_policy/ and umi/)",
  )
  parser.add_argument("--out", type=pathlib.Path, default=FIXTURES / "released_pose_parity.npz")
  args = parser.parse_args()
  sys.path.insert(0, str(args.released_root.resolve()))
  rp.stub_unavailable_packages()
  stub_robot_packages()
  torch.manual_seed(0)
  arrays = {**pose_case(), **convention_case()}
  np.savez_compressed(args.out, **arrays)
  print(f"wrote {args.out}: {len(arrays)} arrays, {args.out.stat().st_size / 1e3:.0f} kB")
  for path in (KV_CHECKPOINT, PRETRAIN_CHECKPOINT):
    print(f"wrote {path}: {path.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
  main()
