"""`controlvla masks`: a written dataset in, a masked copy out that the pipeline reads aligned."""

import json

import numpy as np
import pytest

from controlvla_jax import cli
from controlvla_jax.data import droid, frames, rlds, writer
from controlvla_jax.objects import extract, files, masks as masks_lib, provenance

H, W = 24, 32
NAMES = ["white cube", "grey box"]
LENGTHS = (5, 6, 0)  # the last episode is empty


def scene(t: int, box: bool = True) -> np.ndarray:
  """A white square that moves 3 px a step, and a grey box that stays (unless taken away)."""
  f = np.zeros((H, W, 3), np.uint8)
  f[4:12, 2 + 3 * t : 10 + 3 * t] = 255
  if box:
    f[14:22, 22:30] = 128
  return f


def episode(i: int, T: int) -> dict:
  r = np.random.default_rng(i)
  image = np.zeros((T, H, W, 3), np.uint8)
  for t in range(T):
    image[t] = scene(t, box=not (i == 1 and t >= 3))  # episode 1 loses its box at step 3
  obs = {
    "wrist_image_left": image,
    "cartesian_position": r.normal(size=(T, 6)),
    "gripper_position": r.uniform(size=(T, 1)),
  }
  return {
    "steps": {
      "observation": obs,
      "action": r.normal(size=(T, 7)),
      "language_instruction": f"task {i}",
    },
    "episode_metadata": {"file_path": f"lab/success/ep{i}/trajectory.h5"},
  }


class Threshold(masks_lib.MaskProvider):
  """Object 0: bright pixels; object 1: mid-grey pixels. Counts the episodes it sees."""

  def __init__(self, log: list, fail_on: int | None = None):
    self.log, self.fail_on = log, fail_on

  def start(self, first_frame, prompt):
    assert list(prompt) == NAMES
    if len(self.log) == self.fail_on:
      raise RuntimeError("stopped")
    self.log.append(int(first_frame[4:12].argmax() // 3 % W))

  def track(self, frame):
    g = frame[..., 1].astype(int)
    return np.stack([g > 200, (g > 90) & (g < 170)]).astype(np.uint8)


@pytest.fixture
def data_dir(tmp_path):
  writer.write_dataset(
    (episode(i, T) for i, T in enumerate(LENGTHS)), str(tmp_path), "toy", image_shape=(H, W, 3)
  )
  return tmp_path


def _read(data_dir, name: str, num_objects: int) -> list[dict]:
  """Episodes through the pipeline's own reader (rlds.read_episodes)."""
  builder = rlds.open_builder(name, str(data_dir))
  droid.check_schema(builder.info.features, builder.data_dir, "wrist_image_left", num_objects)
  files, _ = rlds.host_files(builder, "train", 0, 1)
  return list(rlds.read_episodes(builder, files, rlds.Fields("wrist_image_left", num_objects)))


def _iou(a, b) -> float:
  return (a & b).sum() / max((a | b).sum(), 1)


def test_masks_come_back_through_the_pipeline_aligned_with_their_frames(data_dir):
  report = extract.extract_masks(
    str(data_dir), "toy", "toy_masks", NAMES, lambda i: Threshold([]), progress=False
  )
  source, masked = _read(data_dir, "toy", 0), _read(data_dir, "toy_masks", 2)
  assert [len(ep["pose"]) for ep in masked] == list(LENGTHS)
  for src, ep in zip(source, masked, strict=True):
    assert ep["masks"].shape == (len(ep["pose"]), 2, H, W) and ep["masks"].dtype == np.uint8
    for key in ("pose", "gripper", "action", "instructions", "file_path"):
      np.testing.assert_array_equal(ep[key], src[key])
    for t, jpeg in enumerate(ep["image"]):  # step t's masks are step t's frame's objects
      cube = frames.decode(jpeg, H)[..., 1] > 200
      assert _iou(ep["masks"][t, 0].astype(bool), cube) > 0.9
      assert _iou(ep["masks"][t, 0].astype(bool), scene(t)[..., 1] > 200) > 0.9
      if t:
        assert _iou(ep["masks"][t, 0].astype(bool), scene(t - 1)[..., 1] > 200) < 0.7
  box = [o for o in report["episodes"][1]["objects"] if o["name"] == "grey box"][0]
  assert box == {"name": "grey box", "empty_steps": 3, "first_seen": 0, "lost_at": 3}
  assert report["episodes"][2]["steps"] == 0
  stage = extract.stage_dir(data_dir, "toy_masks")
  assert json.loads((stage / "report.json").read_text()) == report


def test_a_stopped_run_resumes_with_the_episodes_already_done(data_dir):
  first = []
  with pytest.raises(RuntimeError, match="stopped"):
    extract.extract_masks(
      str(data_dir),
      "toy",
      "toy_masks",
      NAMES,
      lambda i: Threshold(first, fail_on=1),
      progress=False,
    )
  assert first == [2]  # episode 0 done (its cube starts at column 2), then episode 1 failed
  second = []
  report = extract.extract_masks(
    str(data_dir), "toy", "toy_masks", NAMES, lambda i: Threshold(second), progress=False
  )
  assert second == [2]  # only episode 1 (the empty episode needs no provider)
  assert [e["reused"] for e in report["episodes"]] == [True, False, False]
  assert len(_read(data_dir, "toy_masks", 2)) == 3
  again = lambda overwrite: extract.extract_masks(
    str(data_dir),
    "toy",
    "toy_masks",
    NAMES[::-1],  # other options than the stage's
    lambda i: Threshold([]),
    prompt=NAMES,
    progress=False,
    overwrite=overwrite,
  )
  with pytest.raises(ValueError, match="already exists.*--overwrite"):
    again(False)
  import shutil

  shutil.rmtree(data_dir / "toy_masks")  # the stage alone: a resume with other options
  with pytest.raises(ValueError, match="--overwrite to make them afresh"):
    again(False)
  report = again(True)
  assert [e["reused"] for e in report["episodes"]] == [False] * 3
  assert report["objects"] == NAMES[::-1]


def test_the_command_with_mask_files_reuses_a_stage(data_dir, capsys):
  extract.extract_masks(
    str(data_dir), "toy", "toy_masks", NAMES, lambda i: Threshold([]), progress=False
  )
  stage = extract.stage_dir(data_dir, "toy_masks")
  assert (
    cli.main(
      [
        "masks",
        "--data-dir",
        str(data_dir),
        "--dataset",
        "toy",
        "--out",
        "again",
        "--provider",
        "files",
        "--masks-dir",
        str(stage),
        "--quiet",
      ]
    )
    == 0
  )
  printed = capsys.readouterr().out
  assert "episode 1 (6 steps): 'grey box' lost at step 3, 3 empty steps" in printed
  assert "3 episodes (0 from staged masks), 1 with empty or lost masks" in printed
  for a, b in zip(_read(data_dir, "toy_masks", 2), _read(data_dir, "again", 2), strict=True):
    np.testing.assert_array_equal(a["masks"], b["masks"])
  with pytest.raises(ValueError, match="overwrite the input"):
    extract.extract_masks(str(data_dir), "toy", "toy", NAMES, lambda i: Threshold([]))


def test_the_command_with_grounded_sam2_from_model_dirs(data_dir, tmp_path):
  pytest.importorskip("transformers")
  import torch

  from controlvla_jax.objects import grounded_sam2

  before = torch.get_num_threads()
  torch.set_num_threads(1)
  try:
    detector, segmenter = grounded_sam2.save_tiny(tmp_path / "models")
    assert (
      cli.main(
        [
          "masks",
          "--data-dir",
          str(data_dir),
          "--dataset",
          "toy",
          "--out",
          "gs",
          "--objects",
          ",".join(NAMES),
          "--detector",
          detector,
          "--segmenter",
          segmenter,
          "--box-threshold",
          "0",
          "--quiet",
        ]
      )
      == 0
    )
  finally:
    torch.set_num_threads(before)
  eps = _read(data_dir, "gs", 2)
  assert [ep["masks"].shape for ep in eps] == [(T, 2, H, W) for T in LENGTHS]
  assert any(ep["masks"].any() for ep in eps)


def _masks_cli(data_dir, masks_dir, *extra) -> list[str]:
  argv = ["masks", "--data-dir", str(data_dir), "--dataset", "toy", "--provider", "files"]
  return [*argv, "--masks-dir", str(masks_dir), "--quiet", *extra]


def test_masks_overwrite_recomputes_changed(data_dir, tmp_path, capsys):
  made = tmp_path / "made"
  source = _read(data_dir, "toy", 0)
  for i, T in enumerate(LENGTHS):
    masks = np.zeros((T, 2, H, W), np.uint8)
    masks[:, 0, :4, :4] = 1
    masks[:, 1, -4:, -4:] = 1
    files.save_episode(made, i, masks, names=NAMES)
  assert cli.main(_masks_cli(data_dir, made, "--out", "toy_m")) == 0
  capsys.readouterr()
  assert cli.main(_masks_cli(data_dir, made, "--out", "toy_m")) == 2  # exists: names the flag
  assert "already exists (hint: --overwrite replaces it" in capsys.readouterr().err
  fixed = np.zeros((LENGTHS[1], 2, H, W), np.uint8)
  fixed[:, 0, 10:14, 10:14] = 1  # the user fixes episode 1's masks
  files.save_episode(made, 1, fixed, names=NAMES)
  assert cli.main(_masks_cli(data_dir, made, "--out", "toy_m", "--overwrite")) == 0
  out = capsys.readouterr().out
  assert (
    "3 episodes (2 from staged masks, 1 made again (their frames or mask files changed))" in out
  )
  eps = _read(data_dir, "toy_m", 2)
  np.testing.assert_array_equal(eps[1]["masks"], fixed)  # the fixed masks, not the staged ones
  assert eps[0]["masks"][:, 0, :4, :4].all() and len(eps) == len(source)
  record = provenance.read(data_dir / "toy_m" / "1.0.1")
  assert record["objects"] == NAMES and record["provider"] == f"files {made}"
  assert [e["episode"] for e in record["episodes"]] == [0, 1, 2]
  assert len({e["digest"] for e in record["episodes"]}) == 3


def test_masks_names_every_missing_file_and_reads_a_split(data_dir, tmp_path, capsys):
  made = tmp_path / "made"
  masks = np.ones((LENGTHS[1], 2, H, W), np.uint8)
  files.save_episode(made, 1, masks, names=NAMES)
  assert cli.main(_masks_cli(data_dir, made, "--out", "m")) == 2
  err = capsys.readouterr().err
  assert "has no masks for 2 of 3 episodes: episode_000000, episode_000002" in err
  assert cli.main(_masks_cli(data_dir, made, "--out", "m", "--split", "train[1:2]")) == 0
  (ep,) = _read(data_dir, "m", 2)
  assert ep["masks"].shape == (LENGTHS[1], 2, H, W) and ep["masks"].all()
  assert provenance.read(data_dir / "m" / "1.0.1")["split"] == "train[1:2]"
