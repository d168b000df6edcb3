"""Frames of one window: decode, resize to the model's size, augment; NumPy + OpenCV.

One parameter draw per window, so the T_o frames (and their object masks) get the same crop and
rotation. Colour jitter is one 3x4 affine colour map per frame: brightness, contrast and
saturation are exact (torchvision's definitions, in the order b, c, s), and the hue shift is a
rotation about the grey axis in YIQ space (the usual linear stand-in for an HSV hue shift), so the
whole jitter costs one `cv2.transform`. Masks follow the geometry with nearest-neighbour sampling
and never the colour. `eval_transform` (a centre crop of the same size, no jitter) is what the
server applies to live frames, so training and serving crop alike.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

_GREY = np.array([0.299, 0.587, 0.114])
_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


@dataclasses.dataclass(frozen=True)
class Params:
  """One window's augmentation: crop (side and top-left, as fractions), rotation, colour."""

  crop_scale: float = 1.0
  crop_x: float = 0.0  # top-left corner in [0, 1 - crop_scale], as a fraction of the side
  crop_y: float = 0.0
  angle_deg: float = 0.0
  brightness: float = 1.0
  contrast: float = 1.0
  saturation: float = 1.0
  hue: float = 0.0  # fraction of a full turn, as torchvision's ColorJitter


def eval_params(crop_scale: float) -> Params:
  """The deterministic transform: a centred crop of the training crop's size."""
  offset = (1.0 - crop_scale) / 2
  return Params(crop_scale, offset, offset)


def sample_params(
  rng: np.random.Generator,
  crop_scale: float,
  rotation_deg: float,
  jitter: tuple[float, float, float, float],
) -> Params:
  b, c, s, h = jitter
  x, y = rng.uniform(0.0, 1.0 - crop_scale, size=2)
  return Params(
    crop_scale,
    x,
    y,
    rng.uniform(-rotation_deg, rotation_deg),
    rng.uniform(max(0.0, 1 - b), 1 + b),
    rng.uniform(max(0.0, 1 - c), 1 + c),
    rng.uniform(max(0.0, 1 - s), 1 + s),
    rng.uniform(-h, h),
  )


def decode(jpeg: bytes, size: int) -> np.ndarray:
  """JPEG bytes -> uint8 [H', W', 3] RGB, decoded at 1/2, 1/4 or 1/8 scale where that stays >= size.

  Raises:
    ValueError for bytes that are not a decodable image.
  """
  buf = np.frombuffer(jpeg, np.uint8)
  h, w = _jpeg_size(buf)
  flags = cv2.IMREAD_COLOR_RGB
  for factor, reduced in (
    (8, cv2.IMREAD_REDUCED_GRAYSCALE_8),
    (4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
    (2, cv2.IMREAD_REDUCED_GRAYSCALE_2),
  ):
    if min(h, w) >= factor * size:  # the DCT-domain downscale is nearly free and anti-aliased
      flags = reduced | cv2.IMREAD_COLOR_RGB  # the GRAYSCALE name only picks the scale here
      break
  try:
    image = cv2.imdecode(buf, flags)
  except cv2.error as e:
    raise ValueError(f"undecodable JPEG: {e}") from e
  if image is None:
    raise ValueError("undecodable JPEG")
  return image


def jpeg_round_trip(images: np.ndarray, quality: int) -> np.ndarray:
  """uint8 [..., H, W, 3] RGB frames encoded as JPEG at `quality` and decoded by `decode`, as the
  frames of a dataset written at that quality come out of the pipeline (libjpeg's 4:2:0 chroma
  subsampling included: at 64 px it moves colour edges by tens of levels)."""
  images = np.asarray(images, np.uint8)
  flat = images.reshape(-1, *images.shape[-3:])
  out = np.empty_like(flat)
  for i, frame in enumerate(flat):
    out[i] = decode(jpeg_encode(frame, quality), min(frame.shape[:2]))
  return out.reshape(images.shape)


def jpeg_encode(image_HxWx3: np.ndarray, quality: int) -> bytes:
  """uint8 [H, W, 3] RGB -> JPEG bytes at `quality` (libjpeg's, as datasets are written)."""
  params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
  ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image_HxWx3[..., ::-1]), params)  # BGR in
  if not ok:
    raise ValueError(f"cannot JPEG-encode a frame of shape {image_HxWx3.shape}")
  return buf.tobytes()


def _jpeg_size(buf: np.ndarray) -> tuple[int, int]:
  """(H, W) from the JPEG's SOF marker, without decoding."""
  i = 2
  while i + 9 < len(buf):
    marker, length = buf[i + 1], (int(buf[i + 2]) << 8) + int(buf[i + 3])
    if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
      return (int(buf[i + 5]) << 8) + int(buf[i + 6]), (int(buf[i + 7]) << 8) + int(buf[i + 8])
    i += 2 + length
  return 0, 0


INTERPOLATION = {"area": cv2.INTER_AREA, "cubic": cv2.INTER_CUBIC}


def transform(
  images: np.ndarray,
  masks: np.ndarray | None,
  size: int,
  p: Params,
  *,
  crop_left: float = 0.0,
  interpolation: str = "area",
):
  """Resize + crop + rotate + colour, the same geometry for every frame.

  Args:
    images: uint8 [T, H, W, 3] (or a list of differently sized frames).
    masks: uint8 [T, N, h, w] or None; any resolution, they are mapped to the same view.
    size: output side S.
    p: the window's parameters.
    crop_left: the fraction of each frame's width dropped at its left before the resize
      (data.image_crop_left; masks lose the same fraction of theirs).
    interpolation: the resize's, "area" or "cubic" (data.resize_interpolation).
  Returns:
    (uint8 [T, S, S, 3], uint8 [T, N, S, S] or None)
  """
  if crop_left:
    images = [left_cropped(image, crop_left) for image in images]
    if masks is not None:
      masks = masks[..., round(crop_left * masks.shape[-1]) :]
  resize = INTERPOLATION[interpolation]
  M = _affine(size, p)
  warp = lambda x, interp: cv2.warpAffine(
    x, M, (size, size), flags=interp | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
  )
  colour = _colour_map(p)
  out = []
  for image in images:
    x = warp(cv2.resize(image, (size, size), interpolation=resize), cv2.INTER_LINEAR)
    if colour is not None:
      gain, blend = colour  # the offset blends towards this frame's own mean grey (contrast)
      x = cv2.transform(
        x, np.concatenate([gain, np.full((3, 1), blend * np.dot(cv2.mean(x)[:3], _GREY))], 1)
      )
    out.append(x)
  out_masks = None
  if masks is not None:
    out_masks = (
      np.stack([_masks(m, size, M) for m in masks])
      if len(masks)
      else np.zeros((0, masks.shape[1], size, size), np.uint8)
    )
  return np.stack(out) if out else np.zeros((0, size, size, 3), np.uint8), out_masks


def eval_transform(
  images: np.ndarray, masks: np.ndarray | None, size: int, crop_scale: float, **geometry
):
  """The serving-time transform of raw frames (uint8 [T, H, W, 3], masks [T, N, h, w]);
  `geometry`: transform's crop_left and interpolation."""
  return transform(images, masks, size, eval_params(crop_scale), **geometry)


def left_cropped(image_HxWx3: np.ndarray, fraction: float) -> np.ndarray:
  """The image without the `fraction` of its width at the left."""
  return image_HxWx3[:, round(fraction * image_HxWx3.shape[1]) :]


def geometry(data_cfg) -> dict:
  """transform's keyword arguments from a DataConfig."""
  return {"crop_left": data_cfg.image_crop_left, "interpolation": data_cfg.resize_interpolation}


def _masks(masks_NxHxW: np.ndarray, size: int, M: np.ndarray) -> np.ndarray:
  """One nearest-neighbour warp per mask, straight from its own resolution (no resize pass)."""
  h, w = masks_NxHxW.shape[-2:]
  sx, sy = w / size, h / size  # output pixel centres of the S x S view -> the mask's pixel centres
  to_mask = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5]]) @ np.vstack([M, [0, 0, 1]])
  flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
  out = [
    cv2.warpAffine(
      np.ascontiguousarray(m), to_mask, (size, size), flags=flags, borderMode=cv2.BORDER_REPLICATE
    )
    for m in masks_NxHxW
  ]
  return np.stack(out) if out else np.zeros((0, size, size), np.uint8)


def _affine(size: int, p: Params) -> np.ndarray:
  """2x3 map from output pixel centres to input pixel centres (cv2's inverse-map convention)."""
  side = p.crop_scale * size
  centre_src = np.array([p.crop_x * size + side / 2, p.crop_y * size + side / 2]) - 0.5
  a = np.deg2rad(p.angle_deg)
  A = (side / size) * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
  t = centre_src - A @ np.full(2, (size - 1) / 2)
  return np.concatenate([A, t[:, None]], 1)


def _colour_map(p: Params):
  """(3x3 gain, offset factor) of the colour jitter, or None when it is the identity.

  Saturation blends with the grey image and the hue turn is a rotation about the grey axis in
  YIQ; both keep every pixel's grey level, so contrast's blend towards the mean grey commutes
  with them and the whole jitter is x -> c*b*H*S x + (1 - c)*b*mean_grey.
  """
  if (p.brightness, p.contrast, p.saturation, p.hue) == (1.0, 1.0, 1.0, 0.0):
    return None
  sat = p.saturation * np.eye(3) + (1 - p.saturation) * np.outer(np.ones(3), _GREY)
  a = 2 * np.pi * p.hue
  rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
  hue = np.linalg.inv(_YIQ) @ rot @ _YIQ
  return p.contrast * p.brightness * hue @ sat, (1 - p.contrast) * p.brightness
