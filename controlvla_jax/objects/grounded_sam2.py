"""GroundingDINO + SAM2, the paper's mask pipeline, through Hugging Face transformers.

On an episode's first frame Grounding DINO scores every query box against each object name's
tokens, and each object takes its best box (greedily, one box per object, at least
`box_threshold`). SAM2's video model then segments those boxes and propagates them one streamed
frame at a time, the same path offline (`controlvla masks`) and online (the server's tracker).
Object i is SAM2's object id i, so channel i is prompt[i] on every frame; an object without a box
above the threshold gets an all-zero channel for the whole episode. Boxes [N, 4] or points [N, 2]
may be given instead of names (rows of NaN: no prompt for that object).

Weights come from local directories (`from_dirs`, never a download): a Grounding DINO checkpoint
with its processor files and a SAM2 video checkpoint (e.g. IDEA-Research/grounding-dino-tiny and
facebook/sam2.1-hiera-tiny, saved with `save_pretrained`). SAM2's own processors need torchvision,
so frames are resized and normalized here. torch and transformers are imported by this module
only (`pip install torch==2.13.0` for the CPU wheel, then the `segment` extra).
"""

from __future__ import annotations

import copy
import json
import pathlib

import numpy as np
import torch
import transformers
from torch.nn import functional as F

from controlvla_jax.objects import masks as masks_lib

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def phrase_spans(tokenizer, names, input_ids: list[int]) -> list[slice]:
  """Token positions of each name in Grounding DINO's "[CLS] a . b . [SEP]" input."""
  spans, pos = [], 1  # after [CLS]
  for name in names:
    ids = tokenizer(name.strip().lower(), add_special_tokens=False)["input_ids"]
    if not ids or input_ids[pos : pos + len(ids)] != ids:
      raise ValueError(f"cannot find the tokens of {name!r} in the detector's text input")
    spans.append(slice(pos, pos + len(ids)))
    pos += len(ids) + 1  # and the "." after it
  return spans


def assign(scores_NxQ: np.ndarray, threshold: float) -> np.ndarray:
  """int [N]: each object's query, greedily by score and one query per object; -1 for none."""
  best = np.full(scores_NxQ.shape[0], -1)
  used = set()
  for flat in np.argsort(-scores_NxQ, axis=None):
    i, q = np.unravel_index(flat, scores_NxQ.shape)
    if scores_NxQ[i, q] < threshold:
      break
    if best[i] < 0 and q not in used:
      best[i] = q
      used.add(q)
  return best


class GroundedSam2Provider(masks_lib.MaskProvider):
  """MaskProvider over Grounding DINO (detector) and SAM2 video (segmenter) model objects.

  Args:
    detector: `GroundingDinoForObjectDetection`.
    detector_processor: its `GroundingDinoProcessor` (image processor and tokenizer).
    segmenter: `Sam2VideoModel`.
    box_threshold: least detection score (sigmoid of the best token logit) an object's box needs.
    device: torch device; the models are moved there. Default: CUDA if available, else CPU.
    keep_all_memory: keep SAM2's memory of every frame. By default frames further back than
      SAM2 ever reads (max(num_maskmem, max_object_pointers_in_encoder)) are dropped, which
      changes no output and keeps a long online episode's memory bounded.
    image_mean, image_std: SAM2's input normalization (ImageNet's unless given).
  """

  def __init__(
    self,
    detector,
    detector_processor,
    segmenter,
    *,
    box_threshold: float = 0.3,
    device: str | None = None,
    keep_all_memory: bool = False,
    image_mean=IMAGENET_MEAN,
    image_std=IMAGENET_STD,
  ):
    self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    self.detector = detector.to(self.device).eval()
    self.segmenter = segmenter.to(self.device).eval()
    self.processor, self.box_threshold = detector_processor, box_threshold
    c = segmenter.config
    self.history = None if keep_all_memory else max(c.num_maskmem, c.max_object_pointers_in_encoder)
    self._mean = torch.tensor(image_mean, device=self.device)[:, None, None]
    self._std = torch.tensor(image_std, device=self.device)[:, None, None]
    self._session, self._n, self._t, self._size = None, 0, 0, (0, 0)

  @classmethod
  def from_dirs(cls, detector_dir: str, segmenter_dir: str, **kwargs) -> GroundedSam2Provider:
    """Loads both models from local `save_pretrained` directories (no download)."""
    for d in (detector_dir, segmenter_dir):
      if not (pathlib.Path(d) / "config.json").exists():
        raise FileNotFoundError(f"{d} is not a saved transformers model (no config.json)")
    load = dict(local_files_only=True)
    detector = transformers.GroundingDinoForObjectDetection.from_pretrained(detector_dir, **load)
    processor = transformers.GroundingDinoProcessor.from_pretrained(detector_dir, **load)
    segmenter = transformers.Sam2VideoModel.from_pretrained(segmenter_dir, **load)
    pre = pathlib.Path(segmenter_dir) / "preprocessor_config.json"
    if pre.exists():  # a real SAM2 checkpoint's own normalization
      cfg = json.loads(pre.read_text())
      kwargs.setdefault("image_mean", tuple(cfg.get("image_mean", IMAGENET_MEAN)))
      kwargs.setdefault("image_std", tuple(cfg.get("image_std", IMAGENET_STD)))
    return cls(detector, processor, segmenter, **kwargs)

  def spawn(self) -> GroundedSam2Provider:
    """A provider over the same models and settings, with an episode state of its own."""
    other = copy.copy(self)
    other._session, other._n, other._t, other._size = None, 0, 0, (0, 0)
    return other

  @torch.inference_mode()
  def detect(self, frame: np.ndarray, names) -> tuple[np.ndarray, np.ndarray]:
    """float32 boxes [N, 4] (pixel x0, y0, x1, y1; NaN where not found) and scores [N]."""
    text = ". ".join(n.strip().lower() for n in names) + "."
    inputs = self.processor(images=frame, text=text, return_tensors="pt").to(self.device)
    out = self.detector(**inputs)
    probs = out.logits[0].sigmoid()  # [Q, L]
    spans = phrase_spans(self.processor.tokenizer, names, inputs["input_ids"][0].tolist())
    scores = torch.stack([probs[:, s].max(-1).values for s in spans]).float().cpu().numpy()
    query = assign(scores, self.box_threshold)
    cx, cy, w, h = out.pred_boxes[0].float().cpu().numpy().T  # normalized to the frame
    height, width = frame.shape[:2]
    boxes = np.stack(
      [(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height], -1
    ).astype(np.float32)
    boxes = np.where(query[:, None] >= 0, boxes[query.clip(0)], np.nan).astype(np.float32)
    return boxes, np.where(query >= 0, scores[np.arange(len(query)), query.clip(0)], 0.0)

  def start(self, first_frame: np.ndarray, prompt: masks_lib.Prompt) -> None:
    if isinstance(prompt, np.ndarray):
      coords = np.asarray(prompt, np.float32)
    elif any("." in n or not n.strip() for n in prompt):
      raise ValueError(
        f"object names must be non-empty and without '.' (Grounding DINO's "
        f"separator): {list(prompt)}"
      )
    else:
      coords = self.detect(first_frame, list(prompt))[0]
    if coords.ndim != 2 or coords.shape[1] not in (2, 4):
      raise ValueError(f"prompt arrays are boxes [N, 4] or points [N, 2], got {coords.shape}")
    self._n, self._t, self._size = len(coords), 0, tuple(first_frame.shape[:2])
    self._session = transformers.Sam2VideoInferenceSession(
      video_height=self._size[0],
      video_width=self._size[1],
      inference_device=self.device,
      inference_state_device=self.device,
      video_storage_device=self.device,
      dtype=torch.float32,
    )
    s = self.segmenter.config.image_size
    scale = np.array([s / self._size[1], s / self._size[0]] * 2, np.float32)[: coords.shape[1]]
    labels = [2, 3] if coords.shape[1] == 4 else [1]  # box corners, or one positive click
    found = [i for i in range(self._n) if np.isfinite(coords[i]).all()]
    for i in found:  # obj_id i is channel i
      self._session.add_point_inputs(
        self._session.obj_id_to_idx(i),
        0,
        {
          "point_coords": torch.tensor(coords[i] * scale, device=self.device).reshape(1, 1, -1, 2),
          "point_labels": torch.tensor([[labels]], dtype=torch.int32, device=self.device),
        },
      )
    self._session.obj_with_new_inputs = found

  @torch.inference_mode()
  def track(self, frame: np.ndarray) -> np.ndarray:
    if self._session is None:
      raise RuntimeError("call start() before track()")
    if tuple(frame.shape) != (*self._size, 3):
      raise ValueError(f"frame of shape {frame.shape}; this episode's are {(*self._size, 3)}")
    out = np.zeros((self._n, *self._size), np.uint8)
    if self._session.get_obj_num():
      res = self.segmenter(
        inference_session=self._session, frame=self._pixels(frame), frame_idx=self._t
      )
      logits = F.interpolate(
        res.pred_masks.float(), size=self._size, mode="bilinear", align_corners=False
      )[:, 0]
      out[res.object_ids] = (logits > 0).cpu().numpy()
      self._forget_before(self._t)
    self._t += 1
    return out

  def _pixels(self, frame: np.ndarray) -> torch.Tensor:
    """float [3, S, S]: SAM2's input (a square resize, /255, mean/std)."""
    x = torch.tensor(frame, device=self.device).permute(2, 0, 1)[None]  # copies (read-only ok)
    s = self.segmenter.config.image_size
    x = F.interpolate(x.float() / 255, size=(s, s), mode="bilinear", align_corners=False)[0]
    return (x - self._mean) / self._std

  def _forget_before(self, t: int) -> None:
    """Drops what SAM2 will not read again (see `keep_all_memory`); the frame itself always."""
    s = self._session
    for k in [k for k in s.processed_frames if k != t]:  # features of frame t are cached
      del s.processed_frames[k]
    if self.history is None:
      return
    for store in [
      *(o["non_cond_frame_outputs"] for o in s.output_dict_per_obj.values()),
      *s.frames_tracked_per_obj.values(),
    ]:
      for k in [k for k in store if k <= t - self.history]:
        del store[k]


def tiny_models(seed: int = 0, image_size: int = 64):
  """Randomly initialized (detector, detector_processor, segmenter) of a few hundred thousand
  parameters each: the real architectures and code path, for tests and demos without weights.
  Names tokenize to [UNK] pieces, which is enough to locate them in the text input."""
  torch.manual_seed(seed)
  backbone = transformers.SwinConfig(
    image_size=image_size,
    patch_size=4,
    embed_dim=8,
    depths=[1] * 4,
    num_heads=[1] * 4,
    window_size=4,
    out_indices=[2, 3, 4],
  )
  vocab = {t: i for i, t in enumerate(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "."])}
  text = transformers.BertConfig(
    vocab_size=len(vocab),
    hidden_size=16,
    num_hidden_layers=1,
    num_attention_heads=2,
    intermediate_size=32,
  )
  detector = transformers.GroundingDinoForObjectDetection(
    transformers.GroundingDinoConfig(
      backbone_config=backbone,
      text_config=text,
      d_model=32,
      num_queries=16,
      encoder_layers=1,
      decoder_layers=2,
      encoder_ffn_dim=32,
      decoder_ffn_dim=32,
      encoder_attention_heads=2,
      decoder_attention_heads=2,
      encoder_n_points=2,
      decoder_n_points=2,
      max_text_len=64,
    )
  )
  processor = transformers.GroundingDinoProcessor(
    image_processor=transformers.GroundingDinoImageProcessorPil(
      size={"shortest_edge": image_size, "longest_edge": 2 * image_size}
    ),
    tokenizer=transformers.BertTokenizer(vocab=vocab),
  )
  s = image_size
  hiera = transformers.Sam2HieraDetConfig(
    hidden_size=8,
    image_size=[s, s],
    blocks_per_stage=[1, 1, 2, 1],
    embed_dim_per_stage=[8, 16, 32, 64],
    num_attention_heads_per_stage=[1] * 4,
    window_size_per_stage=[2] * 4,
    global_attention_blocks=[3],  # not a stage's first block
    window_positional_embedding_background_size=[2, 2],
  )
  vision = transformers.Sam2VisionConfig(
    backbone_config=hiera,
    backbone_channel_list=[64, 32, 16, 8],
    fpn_hidden_size=128,
    backbone_feature_sizes=[[s // 4] * 2, [s // 8] * 2, [s // 16] * 2],
  )
  # 128 wide: SAM2's memory attention reads 64-channel memories (hard-coded) split from it.
  segmenter = transformers.Sam2VideoModel(
    transformers.Sam2VideoConfig(
      vision_config=vision,
      image_size=s,
      num_maskmem=3,
      max_object_pointers_in_encoder=4,
      prompt_encoder_config=dict(
        hidden_size=128, image_size=s, patch_size=16, mask_input_channels=4
      ),
      mask_decoder_config=dict(
        hidden_size=128, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32
      ),
      memory_attention_hidden_size=128,
      memory_attention_num_layers=1,
      memory_attention_feed_forward_hidden_size=64,
      memory_attention_rope_feat_sizes=[s // 16] * 2,
      memory_encoder_hidden_size=128,
      memory_encoder_output_channels=64,
      mask_downsampler_embed_dim=128,
      memory_fuser_embed_dim=128,
      memory_fuser_intermediate_dim=64,
    )
  )
  with torch.no_grad():  # random weights: every object "present", so masks are not all empty
    segmenter.mask_decoder.pred_obj_score_head.proj_out.bias.fill_(10.0)
  return detector.eval(), processor, segmenter.eval()


def save_tiny(root: str | pathlib.Path, seed: int = 0) -> tuple[str, str]:
  """Saves `tiny_models` as <root>/detector and <root>/segmenter; returns the two directories."""
  detector, processor, segmenter = tiny_models(seed)
  dirs = str(pathlib.Path(root) / "detector"), str(pathlib.Path(root) / "segmenter")
  detector.save_pretrained(dirs[0])
  processor.save_pretrained(dirs[0])
  segmenter.save_pretrained(dirs[1])
  return dirs
