"""A dataset's episodes -> a copy in DROID's schema with `observation/object_masks` added.

Every episode of the split is read in order, a MaskProvider runs over one camera's frames, and
the copy is written through `data.writer` with masks uint8 [N, H, W] at that camera's size
(channel i is names[i]; an input's own masks are replaced). Each episode's masks are staged as
soon as they exist in `<out_data_dir>/<out>.masks/`, in the layout `objects/files.py` reads (so
`--provider files --masks-dir` can reuse them), with a digest of their sources (the frames, and a
mask file's bytes: provenance.py). A rerun reuses a staged episode only while its digest is the
sources' own: a run that stopped part-way resumes, and one whose mask files or frames changed
makes those episodes again (TFDS writes a dataset in one go, so the copying itself starts over).
The stage also gets report.json (per episode and object: the steps without a mask, the first step
seen, the step where a seen object was lost); the dataset gets masks.json (provenance.py).
"""

from __future__ import annotations

import json
import os
import pathlib
import zipfile
from collections.abc import Callable, Sequence

import numpy as np

from controlvla_jax.data import rlds, writer
from controlvla_jax.errors import UserError
from controlvla_jax.objects import files, masks as masks_lib, provenance


def stage_dir(out_data_dir: str | pathlib.Path, out: str) -> pathlib.Path:
  return pathlib.Path(out_data_dir) / f"{out}.masks"


def extract_masks(
  data_dir: str,
  dataset: str,
  out: str,
  names: Sequence[str],
  make_provider: Callable[[int], masks_lib.MaskProvider],
  *,
  prompt: masks_lib.Prompt | None = None,
  image_key: str = "wrist_image_left",
  out_data_dir: str | None = None,
  source: str = "",
  source_files: Callable[[int], list[pathlib.Path]] | None = None,
  split: str = "train",
  overwrite: bool = False,
  progress: bool = True,
) -> dict:
  """Writes `<out_data_dir>/<out>/<version>/` and returns the report (also in the stage).

  Args:
    data_dir, dataset: the input TFDS dataset (`name` or `name:version`).
    out: the new dataset's name; out_data_dir defaults to data_dir.
    names: the N object names, in channel order (report, objects.json).
    make_provider: episode index -> the MaskProvider for that episode.
    prompt: what each provider's start() gets; default `names`.
    image_key: the camera the masks are made from and aligned with.
    source: the provider's description; a stage made with other options is refused (with
      `overwrite`, discarded).
    source_files: episode index -> the files its masks come from (their bytes enter the digest).
    split: the input's split, a TFDS slice allowed ("train[:10]"); episode indices count from
      the start of its split, so a slice keeps each episode's mask file.
    overwrite: replace an existing `out`; episodes whose sources changed are made again.
  """
  import tensorflow_datasets as tfds
  from tqdm import tqdm

  out_data_dir = str(out_data_dir or data_dir)
  builder = rlds.open_builder(dataset, data_dir)
  if pathlib.Path(out_data_dir).resolve() / out == pathlib.Path(builder.data_dir).parent.resolve():
    raise ValueError(f"--out {out!r} would overwrite the input dataset; pick another name")
  spec = builder.info.features["steps"].feature
  if image_key not in spec["observation"]:
    raise ValueError(
      f"{dataset!r} has no observation/{image_key}; cameras: "
      f"{sorted(k for k in spec['observation'] if 'image' in k)}"
    )
  image_shape = tuple(spec["observation"][image_key].shape)
  version = str(builder.info.version)
  target = pathlib.Path(out_data_dir) / out / version
  if target.exists() and not overwrite:
    raise UserError(
      f"dataset {target} already exists", "--overwrite replaces it, making again what changed"
    )
  indices = split_indices(builder, split)
  stage = _open_stage(
    stage_dir(out_data_dir, out),
    dict(dataset=dataset, image_key=image_key, objects=list(names), provider=source),
    overwrite,
  )
  prompt = list(names) if prompt is None else prompt
  episodes_report: list[dict] = []
  bar = tqdm(
    total=len(indices), desc=f"masks {dataset} -> {out}", unit="episode", disable=not progress
  )

  def episodes():
    read = tfds.as_numpy(builder.as_dataset(split=split, shuffle_files=False))
    for i, ep in zip(indices, read, strict=False):
      ep = {
        "steps": _stack(list(ep["steps"]), spec),
        "episode_metadata": {k: v.decode() for k, v in ep.get("episode_metadata", {}).items()},
      }
      path = ep["episode_metadata"].get("file_path", "")
      frames = ep["steps"]["observation"][image_key]
      digest = provenance.digest(frames, source_files(i) if source_files else ())
      masks, staged = _staged(stage, i, path, frames, len(names), digest)
      if masks is None:
        masks = _make(make_provider(i), frames, prompt, len(names))
        _save(stage, i, path, masks, digest)
      ep["steps"]["observation"]["object_masks"] = masks
      episodes_report.append(episode_report(i, path, masks, names, staged, digest))
      bar.update(1)
      bar.set_postfix(reused=sum(e["reused"] for e in episodes_report))
      yield ep

  try:
    written = writer.write_dataset(
      episodes(),
      out_data_dir,
      out,
      version=version,
      image_shape=image_shape,
      num_objects=len(names),
      mask_shape=image_shape[:2],
      overwrite=overwrite,
      description=f"{dataset} with masks of {list(names)} on {image_key} ({source})",
    )
  finally:
    bar.close()
  report = {
    "dataset": dataset,
    "split": split,
    "out": str(written),
    "image_key": image_key,
    "objects": list(names),
    "provider": source,
    "episodes": episodes_report,
  }
  (stage / "report.json").write_text(json.dumps(report, indent=1))
  keep = ("episode", "file_path", "digest")
  record = {k: v for k, v in report.items() if k not in ("out", "episodes")}
  record["episodes"] = [{k: e[k] for k in keep} for e in episodes_report]
  provenance.write(written, record)
  return report


def split_indices(builder, split: str) -> list[int]:
  """The episode indices a split names, counted from the start of its split ("train[5:8]" ->
  [5, 6, 7]); one contiguous slice of one split."""
  import tensorflow_datasets as tfds

  splits = builder.info.splits
  try:
    parts = tfds.core.ReadInstruction.from_spec(split).to_absolute(splits)
  except (ValueError, KeyError, AssertionError) as e:
    raise UserError(
      f"--split {split}: {e}", f"the dataset has the splits {', '.join(splits)}"
    ) from None
  if len(parts) != 1:
    raise UserError(f"--split {split}: give one slice of one split, e.g. train[:10]")
  (part,) = parts
  return list(range(*slice(part.from_, part.to).indices(splits[part.splitname].num_examples)))


def episode_report(
  index: int,
  file_path: str,
  masks: np.ndarray,
  names: Sequence[str],
  staged: str,
  digest: str = "",
) -> dict:
  """Per object of one episode's uint8 [T, N, H, W] masks: empty steps, first seen, lost at."""
  present = masks.any(axis=(2, 3))  # [T, N]
  objects = []
  for k, name in enumerate(names):
    seen = np.flatnonzero(present[:, k])
    first = int(seen[0]) if len(seen) else None
    gone = np.flatnonzero(~present[first:, k]) if first is not None else []
    objects.append(
      {
        "name": name,
        "empty_steps": int((~present[:, k]).sum()),
        "first_seen": first,
        "lost_at": int(first + gone[0]) if len(gone) else None,
      }
    )
  return {
    "episode": index,
    "file_path": file_path,
    "steps": int(masks.shape[0]),
    "reused": staged == "reused",
    "changed": staged == "changed",  # staged masks whose sources changed: made again
    "digest": digest,
    "objects": objects,
  }


def _open_stage(stage: pathlib.Path, options: dict, overwrite: bool) -> pathlib.Path:
  record = stage / "extract.json"
  if record.exists() and json.loads(record.read_text()) != options:
    if not overwrite:
      raise UserError(
        f"{stage} holds masks made with {record.read_text()}, not {options}",
        "use the same options to resume, or --overwrite to make them afresh",
      )
    import shutil

    shutil.rmtree(stage)
  stage.mkdir(parents=True, exist_ok=True)
  record.write_text(json.dumps(options))
  (stage / "objects.json").write_text(json.dumps({"names": options["objects"]}))
  return stage


def _staged(stage, i: int, file_path: str, frames: np.ndarray, n: int, digest: str):
  """(masks, "reused") when episode i's staged masks are those of these sources; else (None,
  "changed") for staged masks of other sources, (None, "new") when none are staged."""
  path = files.episode_stem(stage, i).with_suffix(".npz")
  try:
    with np.load(path) as f:
      masks, staged_path = f["masks"], str(f["file_path"])
      staged_digest = str(f["digest"]) if "digest" in f.files else ""
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # absent or cut short
    return None, "new"
  fits = masks.shape == (len(frames), n, *frames.shape[1:3]) and staged_path == file_path
  return (masks, "reused") if fits and staged_digest == digest else (None, "changed")


def _make(provider, frames: np.ndarray, prompt, n: int) -> np.ndarray:
  if not len(frames):
    return np.zeros((0, n, *frames.shape[1:3]), np.uint8)
  masks = provider.masks_for_episode(frames, prompt)
  if masks.shape != (len(frames), n, *frames.shape[1:3]):
    raise ValueError(
      f"the provider gave masks of shape {masks.shape} for {n} objects and "
      f"frames of shape {frames.shape}"
    )
  return (np.asarray(masks) != 0).astype(np.uint8)


def _save(stage, i: int, file_path: str, masks: np.ndarray, digest: str) -> None:
  path = files.episode_stem(stage, i).with_suffix(".npz")
  tmp = path.with_suffix(".partial.npz")  # renamed into place: a stopped run leaves no half file
  np.savez_compressed(tmp, masks=masks, file_path=np.array(file_path), digest=np.array(digest))
  os.replace(tmp, path)


def _stack(steps: list[dict], spec) -> dict:
  """One episode's steps (dicts of NumPy values) -> arrays [T, ...] and lists of str, by `spec`."""
  import tensorflow_datasets as tfds

  out = {}
  for key in spec.keys():
    feature = spec[key]
    if isinstance(feature, tfds.features.FeaturesDict):
      out[key] = _stack([s[key] for s in steps], feature)
    elif isinstance(feature, tfds.features.Text):
      out[key] = [s[key].decode() for s in steps]
    elif steps:
      out[key] = np.stack([s[key] for s in steps])
    else:  # an empty episode still has its fields, with T = 0
      out[key] = np.zeros((0, *feature.shape), feature.np_dtype)
  return out
