"""Pretrained tensors from local files into a checked NNX state; shared by every conversion here.

Two checks, each raising one `WeightsMismatchError` that lists every problem (never a silent
partial load): `convert` checks a file's tensors against a layout's rules (source names and
shapes), `assemble` checks the converted tensors against the target's abstract state (our paths,
shapes and dtypes). Our own format is an .npz of our paths plus a JSON metadata entry.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Callable, Iterable

import jax
import numpy as np
from flax import nnx

from controlvla_jax.nnx_utils import flat_state, path_str

META_KEY = "__controlvla_meta__"  # the .npz entry holding our format's JSON metadata
FORMAT = "controlvla_jax.weights/1"


class WeightsMismatchError(ValueError):
  """Tensors that do not fit: every missing, extra and mis-shaped one, in one message."""

  def __init__(
    self,
    source: str,
    missing: Iterable[str] = (),
    extra: Iterable[str] = (),
    misshaped: Iterable[tuple[str, tuple, tuple]] = (),
  ):
    self.missing, self.extra, self.misshaped = sorted(missing), sorted(extra), sorted(misshaped)
    lines = [
      f"{source}: the tensors do not match the model "
      f"({len(self.missing)} missing, {len(self.extra)} extra, {len(self.misshaped)} mis-shaped)"
    ]
    lines += [f"  missing:    {k}" for k in self.missing]
    lines += [f"  extra:      {k}" for k in self.extra]
    lines += [
      f"  mis-shaped: {k}: file has {got}, model needs {want}" for k, got, want in self.misshaped
    ]
    super().__init__("\n".join(lines))


@dataclasses.dataclass(frozen=True)
class Rule:
  """One source tensor of the expected `shape`, converted into the tensors at our `targets`."""

  source: str
  shape: tuple[int, ...]
  targets: tuple[str, ...]
  convert: Callable[[np.ndarray], tuple[np.ndarray, ...]] = lambda a: (a,)


def read_tensors(path: str | pathlib.Path) -> dict[str, np.ndarray]:
  """All tensors of a .safetensors, .npz or PyTorch (.pt/.pth/.bin/.ckpt) file, by name."""
  path = pathlib.Path(path)
  if path.suffix == ".safetensors":
    from safetensors.numpy import load_file

    return load_file(str(path))
  if path.suffix == ".npz":
    with np.load(path, allow_pickle=False) as f:
      return {k: f[k] for k in f.files}
  if path.suffix in (".pt", ".pth", ".bin", ".ckpt"):
    return _read_torch(path)
  raise ValueError(f"{path}: unknown weights format (expected .safetensors, .npz, .pt, .pth, .bin)")


def _read_torch(path: pathlib.Path) -> dict[str, np.ndarray]:
  try:
    import torch
  except ImportError:
    raise ImportError(
      f"{path} is a PyTorch file: reading it needs torch. Convert it once where "
      "torch is installed (`controlvla convert-weights`), or save it as "
      ".safetensors"
    ) from None
  try:
    obj = torch.load(path, map_location="cpu", weights_only=True)
  except RuntimeError:  # OpenAI's released CLIP files are TorchScript archives
    obj = torch.jit.load(path, map_location="cpu").state_dict()
  if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
    obj = obj["state_dict"]
  return {k: (v.float() if v.is_floating_point() else v).numpy() for k, v in obj.items()}


def convert(
  tensors: dict[str, np.ndarray],
  rules: list[Rule],
  source: str,
  in_scope: Callable[[str], bool] = lambda k: True,
  ignored: Callable[[str], bool] = lambda k: False,
) -> dict[str, np.ndarray]:
  """Checks `tensors` against `rules`, then converts them: -> {our path: float32 array}.

  Tensors outside `in_scope` (other towers of the same file) and the `ignored` ones are left
  unused; any other tensor without a rule is an error, as is a missing or mis-shaped one.
  """
  by_source = {r.source: r for r in rules}
  missing = [k for k in by_source if k not in tensors]
  misshaped = [
    (k, tuple(tensors[k].shape), r.shape)
    for k, r in by_source.items()
    if k in tensors and tuple(tensors[k].shape) != r.shape
  ]
  extra = [k for k in tensors if in_scope(k) and k not in by_source and not ignored(k)]
  if missing or extra or misshaped:
    raise WeightsMismatchError(source, missing, extra, misshaped)
  out = {}
  for r in rules:
    for target, array in zip(r.targets, r.convert(np.asarray(tensors[r.source])), strict=True):
      out[target] = np.ascontiguousarray(array, np.float32)
  return out


def assemble(abstract: nnx.State, flat: dict[str, np.ndarray], source: str) -> nnx.State:
  """{our path: array} -> a State with exactly `abstract`'s paths, shapes and dtypes."""
  wanted = {path_str(p): (p, v) for p, v in nnx.to_flat_state(abstract)}
  missing = [k for k in wanted if k not in flat]
  extra = [k for k in flat if k not in wanted]
  misshaped = [
    (k, tuple(flat[k].shape), tuple(v.shape))
    for k, (_, v) in wanted.items()
    if k in flat and tuple(flat[k].shape) != tuple(v.shape)
  ]
  if missing or extra or misshaped:
    raise WeightsMismatchError(source, missing, extra, misshaped)
  return nnx.from_flat_state([(p, v.replace(_place(flat[k], v))) for k, (p, v) in wanted.items()])


def _place(array: np.ndarray, like: nnx.Variable) -> jax.Array:
  """`array` in `like`'s dtype, on `like`'s sharding where it has one (else the default device)."""
  return jax.device_put(np.asarray(array, like.dtype), getattr(like.get_value(), "sharding", None))


def apply_to(module: nnx.Module, state: nnx.State) -> None:
  """Writes `state` into `module` in place, after checking it matches the module's own state.

  Each value lands on the sharding of the value it replaces, so a module created sharded stays so.
  """
  flat = {k: np.asarray(v[...]) for k, v in flat_state(state).items()}
  nnx.update(module, assemble(nnx.state(module), flat, type(module).__name__))


def save_npz(path: str | pathlib.Path, state: nnx.State, meta: dict) -> None:
  """Writes `state` in our format: one array per path, plus `meta` (JSON) under META_KEY."""
  arrays = {k: np.asarray(v[...]) for k, v in flat_state(state).items()}
  arrays[META_KEY] = np.array(json.dumps({"format": FORMAT, **meta}))
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  np.savez(path, **arrays)


def read_npz(path: str | pathlib.Path) -> tuple[dict[str, np.ndarray], dict] | None:
  """Our format's (arrays, metadata), or None when the file is not in our format."""
  tensors = read_tensors(path) if str(path).endswith(".npz") else {}
  if META_KEY not in tensors:
    return None
  meta = json.loads(str(tensors.pop(META_KEY)))
  if meta.get("format") != FORMAT:
    raise ValueError(f"{path}: unknown format {meta.get('format')!r} (this version reads {FORMAT})")
  return tensors, meta
