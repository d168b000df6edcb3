"""Model configuration: one frozen dataclass per sub-model, each with a tiny and a paper variant.

The policy config owns `inputs_spec()` and `fake_obs()`; the policy's module owns its factory
(`models.policy.create(cfg, rng)`), so tests, the trainer and the server build the model the
same way and this module does not import the policy.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax import types
from controlvla_jax.errors import UserError
from controlvla_jax.models.attention import Compute


@dataclasses.dataclass(frozen=True)
class VisionConfig:
  image_size: int = 224  # square input, pixels; frames are resized to this by the pipeline
  patch_size: int = 16  # ViT patch edge, pixels
  width: int = 768  # ViT hidden width
  depth: int = 12  # transformer blocks
  num_heads: int = 12
  mlp_ratio: int = 4
  # The MLP activation: True = QuickGELU, x * sigmoid(1.702 x), OpenAI CLIP's own; False = the
  # exact GELU, which is what the released code runs its CLIP weights with (timm 0.9.7 builds
  # `vit_base_patch16_clip_224.openai` with nn.GELU; the QuickGELU variants came later), so the
  # paper config and every imported released ViT use False.
  quick_gelu: bool = True
  # Pixels into the ViT: "unit" = x / 255, as the released encoder feeds its timm CLIP ViT (its
  # image normalizer is the identity; timm models do not normalize); "clip" = CLIP's own
  # per-channel mean/std preprocessing.
  pixel_norm: str = "unit"
  weights: str | None = (
    None  # path of converted weights (see `controlvla convert-weights`); None = from scratch
  )
  kind: str = (
    "vit"  # "vit" (CLIP's layout, the paper's) or "conv" (models/conv_vision.py, for small images)
  )
  conv_channels: tuple[int, ...] = (
    32,
    64,
  )  # conv: patchify to the first, a stride-2 stage per further one
  # conv: K > 0 adds one token per frame of K spatial-softmax keypoints (each feature map's
  # expected x, y over the grid: Levine et al. 2016, robomimic's and Diffusion Policy's encoders),
  # coordinates that move continuously with an object's position in the image; 0: none.
  keypoints: int = 0
  # conv: the feature map the keypoints are read from, an index into [the patchify's map, then
  # each stage's]: 0 is the finest (image_size / patch_size cells a side), -1 the last stage's.
  keypoint_level: int = -1

  def __post_init__(self):
    levels = len(self.conv_channels)
    if (
      self.keypoints < 0
      or (self.keypoints and self.kind != "conv")
      or not -levels <= self.keypoint_level < levels
    ):
      raise UserError(
        f"bad model.vision.keypoints {self.keypoints} (level {self.keypoint_level}) for kind "
        f"{self.kind!r}",
        f"keypoints >= 0, only the conv encoder has them, keypoint_level in [-{levels}, {levels})",
      )

  @property
  def num_tokens(self) -> int:
    """Tokens per frame: ViT: one class token + (image_size / patch_size)^2 patches (197 for
    B/16); conv: one per cell of the grid after the patchify and the stride-2 stages, and the
    keypoint token if any."""
    if self.kind == "conv":
      grid = self.image_size // (self.patch_size * 2 ** (len(self.conv_channels) - 1))
      return grid**2 + (1 if self.keypoints else 0)
    return 1 + (self.image_size // self.patch_size) ** 2


@dataclasses.dataclass(frozen=True)
class DenoiserConfig:
  width: int = 768  # model width of the decoder and of every memory token
  depth: int = 3  # decoder layers
  num_heads: int = 4
  mlp_ratio: int = 4  # FFN hidden = mlp_ratio * width
  dropout: float = 0.1  # on attention weights and residual branches (training only)
  embedding_dropout: float = 0.0  # on the input and memory embeddings: none in the released
  # ControlVLA denoiser (Diffusion Policy's own had p_drop_emb = 0.1)
  causal_self_attention: bool = False  # True: action token i attends to tokens <= i (Diffusion
  # Policy's transformer); the released ControlVLA decoder passes no mask


@dataclasses.dataclass(frozen=True)
class ObjectEncoderConfig:
  num_objects: int = 2  # masks per frame; N in types.Observation
  crop_size: int = 32  # each mask's bounding-box crop is resized to crop_size x crop_size
  cnn_channels: tuple[int, int] = (16, 64)  # each object's shape CNN: conv 1->16, conv 16->64
  norm: str = "group"  # the CNN's norm: "group" (GroupNorm, no batch statistics; the released
  # code has BatchNorm2d) or "none" (imported released weights, BatchNorm folded into the conv)
  norm_groups: int = 4  # GroupNorm groups (16 and 64 channels: 4 and 16 per group)


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
  train_steps: int = 50  # DDPM steps of the training schedule
  inference_steps: int = 16  # DDIM steps at sampling time
  beta_schedule: str = "squaredcos_cap_v2"  # also "linear"
  clip_sample: float = 1.0  # predicted x0 clipped to [-c, c] while sampling; 0 disables
  input_perturbation: float = 0.1  # extra noise on the training noise (Ning et al. 2023)
  # What the denoiser predicts (diffusers' prediction_type): "epsilon" = the noise (the released
  # recipe), "sample" = the clean chunk x_0. With the time step reaching the decoder only as one
  # memory token, a small denoiser fits x_0 far better than the noise (docs/sim_policy.md);
  # "v_prediction" = sqrt(a_t) noise - sqrt(1 - a_t) x_0 (Salimans & Ho 2022), between the two.
  prediction: str = "epsilon"


@dataclasses.dataclass(frozen=True)
class FlowConfig:
  """The flow-matching head (pi0's): x_t = t * noise + (1 - t) * actions, velocity target
  noise - actions, Euler sampling from t = 1 (noise) to 0 (actions); models/flow.py."""

  # Training times t = time_min + (1 - time_min) * Beta(time_beta_a, time_beta_b): pi0's
  # Beta(1.5, 1) scaled to (0.001, 1], which weights the noisier times.
  time_beta_a: float = 1.5
  time_beta_b: float = 1.0
  time_min: float = 0.001
  euler_steps: int = 10  # Euler steps of one chunk at inference (pi0's 10)
  # The denoiser's sinusoidal time embedding (Diffusion Policy's, made for integer steps) reads
  # t * time_scale, so t in [0, 1] spans its frequencies as DDPM's steps do (SD3's 1000).
  time_scale: float = 1000.0

  def __post_init__(self):
    if (
      self.euler_steps < 1
      or not 0.0 <= self.time_min < 1.0
      or min(self.time_beta_a, self.time_beta_b) <= 0
    ):
      raise UserError(
        f"bad model.flow {self}", "euler_steps >= 1, 0 <= time_min < 1, Beta a, b > 0"
      )


HEADS = ("diffusion", "flow")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
  """The whole policy. `object_branch=False` is the pre-training (expert-less) model."""

  name: str = "paper"
  obs_horizon: int = 2  # T_o
  action_horizon: int = 16  # T_a
  action_dim: int = 10  # D_a: 10 = xyz + 6-D rotation + gripper (relative); 7 = DROID's raw action
  proprio_dim: int = 10  # D_p: the same representation of the current end-effector pose
  # Sizes of the proprio vector's parts, in order, each its own linear token per frame (the
  # released encoder's: e.g. (3, 6, 6, 1) = position, rotation, rotation w.r.t. the episode's
  # start, gripper); () = one token per frame from the whole vector through an MLP.
  proprio_keys: tuple[int, ...] = ()
  text_dim: int = 384  # D_t: 384 for MiniLM-L6, 512 for CLIP's text tower
  vision: VisionConfig = VisionConfig()
  # Vision tokens into the model width: "linear" (a trainable projection) or "identity" (none:
  # the released encoder's nn.Identity when the ViT is as wide as the model; widths must match).
  vision_proj: str = "linear"
  denoiser: DenoiserConfig = DenoiserConfig()
  objects: ObjectEncoderConfig = ObjectEncoderConfig()
  # The action head around the shared denoiser: "diffusion" (DDPM training, DDIM sampling, the
  # paper's) or "flow" (flow matching with Euler sampling, the paper's ControlVLA@pi0).
  head: str = "diffusion"
  diffusion: DiffusionConfig = DiffusionConfig()  # read with head "diffusion"
  flow: FlowConfig = FlowConfig()  # read with head "flow"
  object_branch: bool = False  # add the object encoder and the control K/V in every cross-attention
  zero_init_control: bool = True  # ablation switch: False initializes K_z / V_z randomly
  # Matmuls and attention in "float32" or "bfloat16"; parameters, optimizer state, softmax,
  # norms and the loss stay float32 either way (models/attention.py). Serving may pick another.
  compute_dtype: str = "float32"
  # Attention kernel: "auto" (einsum on CPU, cuDNN flash attention on a GPU in bf16, else XLA),
  # "einsum" (hand-written), "xla" / "cudnn" (jax.nn.dot_product_attention); dropout on the
  # attention weights (the denoiser in training) always runs on einsum.
  attention: str = "auto"
  remat: str = "none"  # per ViT block and decoder layer: "none", "full" or "dots" (models/remat.py)

  def __post_init__(self):
    if self.head not in HEADS:
      raise UserError(f"unknown model.head {self.head!r}", f"one of {', '.join(HEADS)}")
    if self.vision_proj not in ("linear", "identity") or (
      self.vision_proj == "identity" and self.vision.width != self.denoiser.width
    ):
      raise UserError(
        f"model.vision_proj={self.vision_proj!r} with a {self.vision.width}-wide encoder and a "
        f"{self.denoiser.width}-wide model",
        "use linear, or identity where the widths are equal",
      )

  @property
  def memory_length(self) -> int:
    """Tokens of the observation memory: T_o x vision tokens, T_o x proprio tokens, text, time."""
    return self.obs_horizon * (self.vision.num_tokens + self.proprio_tokens) + 2

  @property
  def proprio_tokens(self) -> int:
    """Proprio tokens per frame: one per proprio key, or one."""
    return max(len(self.proprio_keys), 1)

  @property
  def control_length(self) -> int:
    """Tokens of the control memory: N x (position, shape) object tokens of the current frame
    (the released control horizon is 1), then the time token."""
    return self.objects.num_objects * 2 + 1

  @property
  def num_objects(self) -> int:
    return self.objects.num_objects if self.object_branch else 0

  @property
  def compute(self):
    """The matmul dtype and attention kernel every module is built with (attention.Compute)."""
    return Compute(self.compute_dtype, self.attention)

  def replace(self, **kw) -> PolicyConfig:
    return dataclasses.replace(self, **kw)

  def with_object_branch(self, zero_init: bool = True) -> PolicyConfig:
    return dataclasses.replace(self, object_branch=True, zero_init_control=zero_init)

  def inputs_spec(self, batch_size: int = 1) -> types.Observation:
    """ShapeDtypeStructs of one observation batch (what the server and the pipeline must send).

    Masks keep T_o frames, as the pipeline writes them; the model reads only the last one.
    """
    s = self.vision.image_size
    masks = None
    if self.object_branch:
      masks = jax.ShapeDtypeStruct(
        (batch_size, self.obs_horizon, self.objects.num_objects, s, s), jnp.uint8
      )
    return types.Observation(
      image=jax.ShapeDtypeStruct((batch_size, self.obs_horizon, s, s, 3), jnp.uint8),
      proprio=jax.ShapeDtypeStruct((batch_size, self.obs_horizon, self.proprio_dim), jnp.float32),
      text_embedding=jax.ShapeDtypeStruct((batch_size, self.text_dim), jnp.float32),
      object_masks=masks,
    )

  def actions_spec(self, batch_size: int = 1) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct((batch_size, self.action_horizon, self.action_dim), jnp.float32)

  def fake_obs(self, batch_size: int = 1, seed: int = 0) -> types.Observation:
    """Random NumPy observation of the right shapes; masks are filled rectangles (some empty)."""
    r = np.random.default_rng(seed)
    spec = self.inputs_spec(batch_size)
    masks = None
    if spec.object_masks is not None:
      masks = np.zeros(spec.object_masks.shape, np.uint8)
      s = self.vision.image_size
      for idx in np.ndindex(*masks.shape[:3]):
        if r.random() < 0.8:  # the rest stay empty, as occluded objects do
          y0, x0 = r.integers(0, s - 2, size=2)
          y1, x1 = y0 + r.integers(2, s - y0 + 1), x0 + r.integers(2, s - x0 + 1)
          masks[idx][y0:y1, x0:x1] = 1
    return types.Observation(
      image=r.integers(0, 256, spec.image.shape, dtype=np.uint8),
      proprio=r.standard_normal(spec.proprio.shape).astype(np.float32),
      text_embedding=r.standard_normal(spec.text_embedding.shape).astype(np.float32),
      object_masks=masks,
    )

  def fake_batch(self, batch_size: int = 2, seed: int = 0) -> types.Batch:
    r = np.random.default_rng(seed + 1)
    shape = self.actions_spec(batch_size).shape
    pad = np.zeros(shape[:2], bool)
    pad[:, -3:] = r.random((batch_size, 3)) < 0.5
    return types.Batch(
      observation=self.fake_obs(batch_size, seed),
      actions=r.uniform(-1, 1, shape).astype(np.float32),
      action_is_pad=pad,
    )


TINY_VISION = VisionConfig(image_size=64, patch_size=16, width=64, depth=2, num_heads=2)
TINY_DENOISER = DenoiserConfig(width=64, depth=2, num_heads=2)


def tiny(**kw) -> PolicyConfig:
  """A policy that compiles in seconds on CPU: what the tests and the built-in demo run."""
  base = PolicyConfig(name="tiny", vision=TINY_VISION, denoiser=TINY_DENOISER)
  return dataclasses.replace(base, **kw)


def paper(**kw) -> PolicyConfig:
  """The paper's policy as released: CLIP ViT-B/16 with the exact GELU (timm 0.9.7's build of the
  OpenAI weights), no projection after it (768 wide, as the model), a 768-wide 3-layer denoiser
  with 4 heads (~28M), and the released proprio encoding (one linear token per key:
  data.proprio="relative")."""
  base = PolicyConfig(
    name="paper",
    proprio_dim=16,
    proprio_keys=(3, 6, 6, 1),
    vision=VisionConfig(quick_gelu=False),
    vision_proj="identity",
  )
  return dataclasses.replace(base, **kw)


SIM_VISION = dataclasses.replace(
  TINY_VISION, kind="conv", patch_size=4, conv_channels=(32, 64), width=128
)
SIM_DENOISER = DenoiserConfig(width=128, depth=3, num_heads=4)


def sim(**kw) -> PolicyConfig:
  """The simulation policy (the demo's and the study's): a small conv encoder that keeps an 8 x 8
  token grid of a 64 px frame, and a 128-wide 3-layer denoiser (~1M parameters) that predicts the
  clean chunk (diffusion.prediction="sample"). Where it departs from the paper's (ViT-B/16 at
  224 px, 768 wide, epsilon prediction) and why: docs/sim_policy.md."""
  base = PolicyConfig(
    name="sim",
    vision=SIM_VISION,
    denoiser=SIM_DENOISER,
    diffusion=DiffusionConfig(prediction="sample"),
  )
  return dataclasses.replace(base, **kw)


VARIANTS = {"tiny": tiny, "paper": paper, "sim": sim}
