"""Writes tests/fixtures/released_parity.npz: the released ControlVLA PyTorch modules on fixed inputs.

The released code (github ControlVLA/ControlVLA at 31b2ad8) is imported module by module from an
extracted tree (its root goes on sys.path; its hydra/zarr stack is never imported): the
dual-attention decoder layer (model/transformer/kvcontrol_transformer.py with modules.py), the
denoiser (model/diffusion/transformer_for_action_kvcontrol_diffusion.py) and the object encoder
(model/vision/oc_obs_encoder.py) at a small width, with seeded weights, the control branch at
zero and at non-zero weights, in evaluation mode; and diffusers' DDIMScheduler with the released
settings (one DDIM chunk and the DDPM forward process). Weights (by their released names),
inputs and outputs go to one small fixture that tests/models/test_released_parity.py reads.
The whole released policy (DiffusionTransformerTimmKVControlPolicy) runs `predict_action` with
the real timm 0.9.7 CLIP ViT (`small_clip_vit`: `vit_base_patch16_clip_224`'s own arguments,
so exact GELU, at width 32, depth 1, 2 heads, 32 px) and a stand-in for CLIP's text features,
and is saved the way the released workspace saves it (tests/fixtures/released_checkpoint.ckpt:
`state_dicts` holds `model` only), for tests/weights/test_released_policy.py and
`controlvla import-released`. The pose-level fixture (raw robot poses -> absolute targets) and
the checkpoints with an EMA, an optimizer and the pre-training class are written by
scripts/make_released_pose_parity.py, which reuses this script's helpers.

torchvision cannot be installed beside this torch: `import timm` reads a few of its names (see
TORCHVISION_STUBS; none is called to build or run a ViT), and oc_obs_encoder.py uses only
`torchvision.transforms.Resize`. The Resize stub resizes as torchvision 0.16 does for tensors
(the version the released pins imply: triton 2.1 goes with torch 2.1):
`F.interpolate(mode="bilinear", align_corners=False, antialias=False)`.

Run it once, in a throwaway venv outside the repository:

  python -m venv /tmp/released_venv
  /tmp/released_venv/bin/pip install torch==2.13.0 numpy scipy diffusers einops dill \
      hydra-core omegaconf "zarr<3" loguru huggingface_hub safetensors pyyaml \
      opencv-python-headless   # cv2: for make_released_pose_parity.py's umi imports
  /tmp/released_venv/bin/pip install --no-deps timm==0.9.7
  git clone https://github.com/ControlVLA/ControlVLA /tmp/ControlVLA   # or any extracted tree
  /tmp/released_venv/bin/python scripts/make_released_parity.py /tmp/ControlVLA
  /tmp/released_venv/bin/python scripts/make_released_pose_parity.py /tmp/ControlVLA

released_parity.npz (float32 unless named; B = 2 except objects/*; weights are seeded
N(0, 0.2^2), norm weights 1 + N(0, 0.1^2), BatchNorm running_var in [0.5, 1.5)):

layer_{zero,live}/w/<name>: per tensor
    KVControlTransformerDecoderLayer state dict by released name (width 32, 4 heads, FFN 128,
    pre-LN, GELU); `zero`: control_in_proj_* all 0
layer_*/in/tgt: [2, 16, 32]
    the layer's input tokens
layer_*/in/memory: [2, 14, 32]
    cross-attention memory (13 + the time token's slot)
layer_*/in/control: [2, 5, 32]
    control memory (4 object tokens + the time token's slot)
layer_*/out: [2, 16, 32]
    the layer's output (eval mode)
denoiser_{zero,live}/w/<name>: per tensor
    TransformerForActionKVControlDiffusion state dict (2 layers, width 32, 4 heads)
denoiser_*/in/sample: [2, 16, 10]
    noisy action chunk
denoiser_*/in/timestep: [2] int64
    3 and 41
denoiser_*/in/cond: [2, 13, 32]
    obs tokens; the denoiser appends its time token last
denoiser_*/in/control: [2, 4, 32]
    object tokens; the same time token is appended last
denoiser_*/out: [2, 16, 10]
    predicted epsilon
objects/w/<name>: per tensor
    OCObsEncoder (2 objects, 64 px, sine position + graycnn shape; BatchNorm in eval)
objects/in/masks: [3, 2, 64, 64]
    0/1 masks [B, object, H, W]: big box, ellipse; one row, corner pixel; empty, full
objects/out: [3, 4, 32]
    tokens per object in order: position, shape (o0 pos, o0 shape, o1 pos, o1 shape)
ddim/alphas_cumprod: [50]
    squaredcos_cap_v2 schedule
ddim/timesteps: [16] int64
    the 16 DDIM timesteps: 45, 42, ..., 3, 0
ddim/in/x0, ddim/in/noise, ddim/in/t_noise: [2, 16, 10], [2, 16, 10], [2] int64
    add_noise inputs (t = 0, 37)
ddim/out/noisy: [2, 16, 10]
    add_noise(x0, noise, t_noise)
ddim/in/x_T, ddim/out/x_0: [2, 16, 10]
    one 16-step DDIM chunk from x_T with eps = tanh(0.7 x + 0.01 t)
policy/in/pixels: [2, 2, 32, 32, 3] uint8
    frames [B, T_o, H, W, C], oldest first; the policy sees x / 255 as [B, T_o, C, H, W]
policy/in/robot0_eef_pos, .../robot0_eef_rot_axis_angle, .../robot0_eef_rot_axis_angle_wrt_start,
    .../robot0_gripper_width: [2, 2, D], D = 3, 6, 6, 1
    predict_action's low-dim inputs before its normalizer: random numbers, not poses
policy/in/masks: [2, 2, 32, 32]
    current-frame object masks [B, object, H, W] (0/1)
policy/in/text_feature: [24]
    the stand-in text feature (StandInTextEncoder)
policy/in/noise: [2, 16, 10]
    the initial DDIM sample (predict_action's first draw)
policy/out/action: [2, 16, 10]
    predict_action()["action"], unnormalized; the normalizer (random statistics) is only in the
    checkpoint
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import pathlib
import sys
import types

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler  # before the torchvision stub, which diffusers would probe

WIDTH, HEADS, LAYERS = 32, 4, 2
ACTION_DIM, ACTION_HORIZON = 10, 16
MEMORY_TOKENS = 13  # = our tiny-parity config's memory_length - 1 (2 x (5 + 1) + 1)
NUM_OBJECTS, MASK_SIDE = 2, 64
CONTROL_TOKENS = 2 * NUM_OBJECTS
BATCH = 2
# What `import timm` (0.9.7) reads from torchvision: module -> names (layers/norm_act.py,
# data/dataset_factory.py, data/transforms*.py); InterpolationMode is left out on purpose (timm
# falls back when it cannot import it).
TORCHVISION_STUBS = {
  "torchvision": (),
  "torchvision.ops": (),
  "torchvision.ops.misc": ("FrozenBatchNorm2d",),
  "torchvision.datasets": ("CIFAR10", "CIFAR100", "FashionMNIST", "ImageFolder", "KMNIST", "MNIST"),
  "torchvision.transforms": (),
  "torchvision.transforms.functional": (),
}


def stub_unavailable_packages() -> None:
  """torchvision cannot be installed beside this torch: stub the names that `import timm` 0.9.7
  touches (none is called when a ViT is built or run) and the Resize oc_obs_encoder.py uses."""

  class Resize(torch.nn.Module):
    def __init__(self, size):
      super().__init__()
      self.size = list(size)

    def forward(self, img):
      return F.interpolate(
        img[None], size=self.size, mode="bilinear", align_corners=False, antialias=False
      )[0]

  def unavailable(name):
    def fail(*args, **kwargs):
      raise NotImplementedError(f"torchvision.{name} is a stub here")

    return type(name, (), {"__init__": fail})

  mods = {n: types.ModuleType(n) for n in TORCHVISION_STUBS}
  for name, mod in mods.items():
    mod.__path__ = []  # a package, so that its submodules import
    parent, _, child = name.rpartition(".")
    if parent:
      setattr(mods[parent], child, mod)
    for attr in TORCHVISION_STUBS[name]:
      setattr(mod, attr, unavailable(attr))
  mods["torchvision.transforms"].Resize = Resize
  sys.modules.update(mods)
  # transformer_text_encoder.py imports CLIP from transformers; StandInTextEncoder replaces it
  tr = types.ModuleType("transformers")
  tr.CLIPTokenizer = tr.CLIPModel = None
  sys.modules.setdefault("transformers", tr)


def randomize(module: torch.nn.Module, seed: int, scale: float = 0.2) -> None:
  """Seeded weights of a visible size everywhere (the released init is 0.02 or randn)."""
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for name, t in module.state_dict().items():
      if not t.is_floating_point() or t.numel() == 0:
        continue
      r = torch.randn(t.shape, generator=g)
      if name.endswith("running_var"):
        t.copy_(0.5 + torch.rand(t.shape, generator=g))
      elif name.endswith(".weight") and name.split(".")[-2].startswith(("norm", "ln_f", "bn")):
        t.copy_(1.0 + 0.1 * r)
      else:
        t.copy_(scale * r)


def zero_control(module: torch.nn.Module) -> None:
  with torch.no_grad():
    for name, t in module.state_dict().items():
      if "control_in_proj" in name:
        t.zero_()


def tensors(prefix: str, state: dict) -> dict:
  return {f"{prefix}/w/{k}": v.detach().numpy() for k, v in state.items()}


def decoder_layer_cases() -> dict:
  from diffusion_policy.model.transformer.kvcontrol_transformer import (
    KVControlTransformerDecoderLayer,
  )

  out = {}
  g = torch.Generator().manual_seed(1)
  tgt = torch.randn(BATCH, ACTION_HORIZON, WIDTH, generator=g)
  memory = torch.randn(BATCH, MEMORY_TOKENS + 1, WIDTH, generator=g)
  control = torch.randn(BATCH, CONTROL_TOKENS + 1, WIDTH, generator=g)
  for case, zero in (("layer_zero", True), ("layer_live", False)):
    layer = KVControlTransformerDecoderLayer(
      d_model=WIDTH,
      nhead=HEADS,
      dim_feedforward=4 * WIDTH,
      dropout=0.1,
      activation="gelu",
      batch_first=True,
      norm_first=True,
    )
    randomize(layer, seed=10)
    if zero:
      zero_control(layer)
    layer.eval()
    with torch.no_grad():
      y = layer(tgt, memory, control)
    out.update(tensors(case, layer.state_dict()))
    out.update(
      {
        f"{case}/in/tgt": tgt.numpy(),
        f"{case}/in/memory": memory.numpy(),
        f"{case}/in/control": control.numpy(),
        f"{case}/out": y.numpy(),
      }
    )
  return out


def denoiser_cases() -> dict:
  from diffusion_policy.model.diffusion.transformer_for_action_kvcontrol_diffusion import (
    TransformerForActionKVControlDiffusion,
  )

  out = {}
  g = torch.Generator().manual_seed(2)
  sample = torch.randn(BATCH, ACTION_HORIZON, ACTION_DIM, generator=g)
  cond = torch.randn(BATCH, MEMORY_TOKENS, WIDTH, generator=g)
  control = torch.randn(BATCH, CONTROL_TOKENS, WIDTH, generator=g)
  timestep = torch.tensor([3, 41])
  for case, zero in (("denoiser_zero", True), ("denoiser_live", False)):
    model = TransformerForActionKVControlDiffusion(
      input_dim=ACTION_DIM,
      output_dim=ACTION_DIM,
      action_horizon=ACTION_HORIZON,
      n_layer=LAYERS,
      n_head=HEADS,
      n_emb=WIDTH,
      max_cond_tokens=MEMORY_TOKENS + 1,
      max_control_cond_tokens=CONTROL_TOKENS + 1,
      p_drop_attn=0.1,
      zeroinit_control=zero,
    )
    randomize(model, seed=20)
    if zero:
      zero_control(model)
    model.eval()
    with torch.no_grad():
      y = model(sample, timestep, cond=cond, control_cond=control)
    out.update(tensors(case, model.state_dict()))
    out.update(
      {
        f"{case}/in/sample": sample.numpy(),
        f"{case}/in/timestep": timestep.numpy(),
        f"{case}/in/cond": cond.numpy(),
        f"{case}/in/control": control.numpy(),
        f"{case}/out": y.numpy(),
      }
    )
  return out


def fixture_masks() -> np.ndarray:
  """[3, N, S, S]: boxes larger and smaller than the 32 crop, a blob, one row, one pixel at the
  edge, an empty mask and a full one."""
  s = MASK_SIDE
  m = np.zeros((3, NUM_OBJECTS, s, s), np.float32)
  m[0, 0, 5:50, 8:60] = 1  # 45 x 52: down-sampled to 32
  yy, xx = np.mgrid[:s, :s]
  m[0, 1] = (yy - 40) ** 2 / 80 + (xx - 20) ** 2 / 30 < 1  # an ellipse, ~18 x 11
  m[1, 0, 30, 10:25] = 1  # one row: the box is widened
  m[1, 1, 63, 0] = 1  # one pixel in the corner
  m[2, 1] = 1  # full; m[2, 0] stays empty
  return m


def object_encoder_case() -> dict:
  from diffusion_policy.model.vision.oc_obs_encoder import OCObsEncoder

  key = "camera0_rgb_narrow_objs"
  meta = {
    "control_obs": {
      key: {
        "shape": [MASK_SIDE, MASK_SIDE],
        "num_objs": NUM_OBJECTS,
        "horizon": 1,
        "type": "rgb",
        "positional_embedding": "sine",
        "local_feature": "graycnn",
      }
    }
  }
  encoder = OCObsEncoder(shape_meta=meta, n_emb=WIDTH)
  randomize(encoder, seed=30, scale=0.5)
  encoder.eval()  # BatchNorm with its (random) running statistics
  masks = torch.from_numpy(fixture_masks())
  with torch.no_grad():
    y = encoder({key: masks})
  return {
    **tensors("objects", encoder.state_dict()),
    "objects/in/masks": masks.numpy(),
    "objects/out": y.numpy(),
  }


def scheduler_case() -> dict:
  """diffusers' DDIMScheduler as the released config builds it: the schedule, the 16 timesteps,
  add_noise, and one whole chunk with a fixed elementwise stand-in for the denoiser."""
  sched = released_ddim()
  sched.set_timesteps(16)
  g = torch.Generator().manual_seed(4)
  x0 = torch.rand(BATCH, ACTION_HORIZON, ACTION_DIM, generator=g) * 2 - 1
  noise = torch.randn(BATCH, ACTION_HORIZON, ACTION_DIM, generator=g)
  t_noise = torch.tensor([0, 37])
  noisy = sched.add_noise(x0, noise, t_noise)
  x = torch.randn(BATCH, ACTION_HORIZON, ACTION_DIM, generator=g)
  x_T = x.clone()
  for t in sched.timesteps:
    eps = torch.tanh(0.7 * x + 0.01 * float(t))  # the stand-in denoiser (tests use the same)
    x = sched.step(eps, t, x).prev_sample
  return {
    "ddim/alphas_cumprod": sched.alphas_cumprod.numpy(),
    "ddim/timesteps": sched.timesteps.numpy(),
    "ddim/in/x0": x0.numpy(),
    "ddim/in/noise": noise.numpy(),
    "ddim/in/t_noise": t_noise.numpy(),
    "ddim/out/noisy": noisy.numpy(),
    "ddim/in/x_T": x_T.numpy(),
    "ddim/out/x_0": x.numpy(),
  }


IMAGE, PATCH, VIT_DEPTH = 32, 16, 1  # the whole-policy case: a 32 px frame, 5 ViT tokens
LOW_DIM = {
  "robot0_eef_pos": 3,
  "robot0_eef_rot_axis_angle": 6,
  "robot0_eef_rot_axis_angle_wrt_start": 6,
  "robot0_gripper_width": 1,
}
TEXT_DIM = 24
CHECKPOINT = (
  pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "released_checkpoint.ckpt"
)


def small_clip_vit(create_model, **kwargs) -> torch.nn.Module:
  """timm 0.9.7's own `vit_base_patch16_clip_224` at a small size: what TransformerObsEncoder's
  `timm.create_model(model_name=..., pretrained=False, global_pool="", num_classes=0)` builds,
  with only the width, depth, heads and image size overridden (timm merges these over the
  variant's arguments, so pre_norm=True, nn.LayerNorm and the default activation stay).

  In timm 0.9.7 (models/vision_transformer.py) the variant passes patch_size=16, embed_dim=768,
  depth=12, num_heads=12, pre_norm=True, norm_layer=nn.LayerNorm and no act_layer, so
  VisionTransformer takes `act_layer or nn.GELU`: exact (erf) GELU; timm 0.9.7 has no QuickGELU
  anywhere. pre_norm also drops the patch conv's bias and adds norm_pre; qkv has a bias; the
  class token is on; global_pool="" keeps every token through the final norm.
  """
  kwargs = {**kwargs, "pretrained": False}  # the released config loads OpenAI weights over it
  vit = create_model(**kwargs, img_size=IMAGE, embed_dim=WIDTH, depth=VIT_DEPTH, num_heads=2)
  block = vit.blocks[0]
  assert type(block.mlp.act) is torch.nn.GELU and block.mlp.act.approximate == "none"
  assert vit.norm_pre.eps == block.norm1.eps == vit.norm.eps == 1e-5
  assert vit.patch_embed.proj.bias is None and vit.cls_token is not None
  return vit


@contextlib.contextmanager
def small_timm_vits():
  """While open, TransformerObsEncoder's `timm.create_model` call builds `small_clip_vit`."""
  import timm

  real = timm.create_model
  timm.create_model = functools.partial(small_clip_vit, real)
  try:
    yield
  finally:
    timm.create_model = real


def released_ddim() -> DDIMScheduler:
  """diffusers' DDIMScheduler with the released policy config's arguments."""
  return DDIMScheduler(
    num_train_timesteps=50,
    beta_start=0.0001,
    beta_end=0.02,
    beta_schedule="squaredcos_cap_v2",
    clip_sample=True,
    set_alpha_to_one=True,
    steps_offset=0,
    prediction_type="epsilon",
  )


class StandInTextEncoder(torch.nn.Module):
  """The released TransformerTextEncoder's interface (frozen CLIP features -> out_projection)
  with a fixed stand-in feature: CLIP's text tower is not part of what is compared here."""

  def __init__(self, feature):
    super().__init__()
    self.feature = feature  # [TEXT_DIM], not a parameter (as CLIP's cached default text)
    self.out_projection = torch.nn.Linear(TEXT_DIM, WIDTH)
    self.frozen = True  # read by the released get_optimizer (the CLIP tower is frozen)

  def forward(self, text):
    return self.out_projection(self.feature)[None].repeat(len(text), 1)


def obs_encoder(meta: dict) -> torch.nn.Module:
  """The released TransformerObsEncoder over `small_clip_vit`, without augmentation (eval)."""
  from diffusion_policy.model.vision.transformer_obs_encoder import TransformerObsEncoder

  with small_timm_vits():
    return TransformerObsEncoder(
      shape_meta=meta,
      model_name="vit_base_patch16_clip_224.openai",
      n_emb=WIDTH,
      pretrained=False,
      transforms=None,
    )


def _normalizer(g):
  from diffusion_policy.common import normalize_util as nu
  from diffusion_policy.model.common.normalizer import LinearNormalizer

  rand = lambda *shape: (torch.randn(*shape, generator=g) * 2).numpy()
  stat = lambda d: nu.array_to_stats(rand(50, d) + rand(d))
  norm = LinearNormalizer()
  norm["action"] = nu.concatenate_normalizer(
    [
      nu.get_range_normalizer_from_stat(stat(3)),
      nu.get_identity_normalizer_from_stat(stat(6)),
      nu.get_range_normalizer_from_stat(stat(1)),
    ]
  )
  for key, d in LOW_DIM.items():
    make = (
      nu.get_identity_normalizer_from_stat if "rot" in key else nu.get_range_normalizer_from_stat
    )
    norm[key] = make(stat(d))
  norm["camera0_rgb_narrow"] = nu.get_image_identity_normalizer()
  norm["camera0_rgb_narrow_objs"] = nu.get_image_identity_normalizer()
  return norm


def policy_case() -> dict:
  """The released DiffusionTransformerTimmKVControlPolicy end to end (predict_action: the
  normalizer, the observation, text and object encoders, the memory layout and 16 DDIM steps),
  with the ViT from timm and CLIP's text features stood in for."""
  from diffusion_policy.model.vision.oc_obs_encoder import OCObsEncoder
  from diffusion_policy.policy.diffusion_transformer_timm_kvcontrol_policy import (
    DiffusionTransformerTimmKVControlPolicy,
  )

  obs_meta = {"camera0_rgb_narrow": {"shape": [3, IMAGE, IMAGE], "horizon": 2, "type": "rgb"}}
  obs_meta.update({k: {"shape": [d], "horizon": 2, "type": "low_dim"} for k, d in LOW_DIM.items()})
  meta = {
    "obs": obs_meta,
    "action": {"shape": [ACTION_DIM], "horizon": ACTION_HORIZON},
    "control_obs": {
      "camera0_rgb_narrow_objs": {
        "shape": [IMAGE, IMAGE],
        "num_objs": NUM_OBJECTS,
        "horizon": 1,
        "type": "rgb",
        "positional_embedding": "sine",
        "local_feature": "graycnn",
      }
    },
  }
  g = torch.Generator().manual_seed(5)
  policy = DiffusionTransformerTimmKVControlPolicy(
    shape_meta=meta,
    noise_scheduler=released_ddim(),
    obs_encoder=obs_encoder(meta),
    control_obs_encoder=OCObsEncoder(shape_meta=meta, n_emb=WIDTH),
    text_encoder=StandInTextEncoder(torch.randn(TEXT_DIM, generator=g)),
    num_inference_steps=16,
    n_layer=LAYERS,
    n_head=HEADS,
    n_emb=WIDTH,
    zeroinit_control=False,
  )
  randomize(policy, seed=50)
  policy.set_normalizer(_normalizer(g))
  policy.eval()
  pixels = torch.randint(0, 256, (BATCH, 2, IMAGE, IMAGE, 3), generator=g, dtype=torch.uint8)
  low = {k: torch.randn(BATCH, 2, d, generator=g) for k, d in LOW_DIM.items()}
  masks = np.zeros((BATCH, NUM_OBJECTS, IMAGE, IMAGE), np.float32)
  masks[0, 0, 3:20, 5:30], masks[0, 1, 10:12, 4:9], masks[1, 0, 20:31, 0:15] = 1, 1, 1
  obs = {"camera0_rgb_narrow": pixels.permute(0, 1, 4, 2, 3).float() / 255.0, **low}
  torch.manual_seed(123)
  noise = torch.randn(BATCH, ACTION_HORIZON, ACTION_DIM)
  torch.manual_seed(123)  # predict_action's first draw is its initial noise
  with torch.no_grad():
    action = policy.predict_action(
      obs,
      text=["the task"] * BATCH,
      control_obs_dict={"camera0_rgb_narrow_objs": torch.from_numpy(masks)},
    )
  save_like_the_workspace(policy, CHECKPOINT)
  out = {
    "policy/in/pixels": pixels.numpy(),
    "policy/in/masks": masks,
    "policy/in/text_feature": policy.text_encoder.feature.numpy(),
    "policy/in/noise": noise.numpy(),
    "policy/out/action": action["action"].numpy(),
  }
  out.update({f"policy/in/{k}": v.numpy() for k, v in low.items()})
  return out


def save_like_the_workspace(
  policy,
  path: pathlib.Path,
  *,
  ema_model=None,
  optimizer=None,
  name: str = "kvcontrol_finetune_umi_diffusion_transformer_timm",
  global_step: int = 801,
  epoch: int = 3,
  n_layer: int = LAYERS,
) -> None:
  """The released BaseWorkspace.save_checkpoint (torch.save with dill: cfg, state_dicts,
  pickles). Its state_dicts follow the workspace's attribute order: `model`, then `ema_model`
  and `optimizer` when given (a workspace with use_ema=False has ema_model None, and one with
  resume=False excludes its optimizer). `_output_dir` is pickled too: a relative run folder."""
  from diffusion_policy.workspace.base_workspace import BaseWorkspace
  from omegaconf import OmegaConf

  class Workspace(BaseWorkspace):
    include_keys = ("global_step", "epoch")

  cfg = OmegaConf.create(
    {
      "name": name,
      "policy": {"n_layer": n_layer, "n_head": HEADS, "n_emb": WIDTH},
      "task": {"dataset": {"language_condition": "the task"}},
    }
  )
  ws = Workspace(cfg, output_dir=f"data/outputs/{name}")
  ws.model, ws.ema_model, ws.optimizer = policy, ema_model, optimizer
  ws.global_step, ws.epoch = global_step, epoch
  ws.save_checkpoint(path=path, use_thread=False)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument(
    "released_root",
    type=pathlib.Path,
    help="an extracted tree of the released repository (holds diffusion_policy/)",
  )
  default_out = (
    pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "released_parity.npz"
  )
  parser.add_argument("--out", type=pathlib.Path, default=default_out)
  args = parser.parse_args()
  sys.path.insert(0, str(args.released_root.resolve()))
  stub_unavailable_packages()
  torch.manual_seed(0)
  arrays = {
    **decoder_layer_cases(),
    **denoiser_cases(),
    **object_encoder_case(),
    **scheduler_case(),
    **policy_case(),
  }
  np.savez_compressed(args.out, **arrays)
  print(f"wrote {args.out}: {len(arrays)} arrays, {args.out.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
  main()
