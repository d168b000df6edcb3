"""`controlvla convert` on small datasets written here in each format's own layout: a LeRobot v3
folder (meta/info.json, episodes and tasks parquet, data parquet, one MP4 per camera and file), a
robomimic HDF5 file and a folder of npz episodes; each read back from the DROID-schema dataset."""

import json
import pathlib

import cv2
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from controlvla_jax import cli
from controlvla_jax.data import actions, convert, lerobot, rlds

H, W, FPS = 24, 32, 10
LENGTHS = (5, 7, 6)  # three episodes; the wrist video puts the third in a second file
TASKS = ("pick up the cube", "push the cube")


def grey(k: int) -> np.ndarray:
  """Frame k of a video: a flat grey that tells the frames apart after lossy coding."""
  return np.full((H, W, 3), 20 + 10 * k, np.uint8)


def write_mp4(path, frames) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (W, H))
  for f in frames:
    out.write(f[..., ::-1])
  out.release()


def state(ep: int, T: int) -> np.ndarray:
  """[T, 7]: x, y, z, roll, pitch, yaw, gripper."""
  t = np.arange(T, dtype=np.float64)[:, None]
  return np.concatenate(
    [0.1 * ep + 0.01 * t, 0.02 * t, 0.3 + 0 * t, 0.1 * t, -0.2 + 0 * t, 0.05 * ep + 0 * t, t / T],
    1,
  ).astype(np.float32)


def write_lerobot_v3(root) -> None:
  """A LeRobot v3.0 dataset as LeRobot lays it out (several episodes per data and video file)."""
  names = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
  video = lambda: {
    "dtype": "video",
    "shape": [3, H, W],
    "names": ["channels", "height", "width"],
    "info": {"video.fps": FPS, "video.codec": "mpeg4", "video.pix_fmt": "yuv420p"},
  }
  scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
  info = {
    "codebase_version": "v3.0",
    "robot_type": "test_arm",
    "total_episodes": len(LENGTHS),
    "total_frames": sum(LENGTHS),
    "total_tasks": len(TASKS),
    "chunks_size": 1000,
    "fps": FPS,
    "splits": {"train": f"0:{len(LENGTHS)}"},
    "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
    "features": {
      "observation.images.top": video(),
      "observation.images.wrist": video(),
      "observation.state": {"dtype": "float32", "shape": [7], "names": names},
      "action": {"dtype": "float32", "shape": [7], "names": names},
      "timestamp": scalar("float32"),
      "frame_index": scalar("int64"),
      "episode_index": scalar("int64"),
      "index": scalar("int64"),
      "task_index": scalar("int64"),
    },
  }
  (root / "meta").mkdir(parents=True)
  (root / "meta" / "info.json").write_text(json.dumps(info, indent=1))
  rows, episodes, start = [], [], 0
  wrist_files, top = [[], []], []
  for ep, T in enumerate(LENGTHS):
    s = state(ep, T)
    wrist_file = 0 if ep < 2 else 1
    wrist_from = len(wrist_files[wrist_file]) / FPS
    top_from = len(top) / FPS
    for t in range(T):
      rows.append(
        {
          "observation.state": s[t].tolist(),
          "action": (s[min(t + 1, T - 1)] + 0.001).tolist(),
          "timestamp": t / FPS,
          "frame_index": t,
          "episode_index": ep,
          "index": start + t,
          "task_index": ep % 2,
        }
      )
      wrist_files[wrist_file].append(grey(start + t))
      top.append(grey(20 - t))
    episodes.append(
      {
        "episode_index": ep,
        "tasks": [TASKS[ep % 2]],
        "length": T,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": start,
        "dataset_to_index": start + T,
        "videos/observation.images.wrist/chunk_index": 0,
        "videos/observation.images.wrist/file_index": wrist_file,
        "videos/observation.images.wrist/from_timestamp": wrist_from,
        "videos/observation.images.wrist/to_timestamp": wrist_from + T / FPS,
        "videos/observation.images.top/chunk_index": 0,
        "videos/observation.images.top/file_index": 0,
        "videos/observation.images.top/from_timestamp": top_from,
        "videos/observation.images.top/to_timestamp": top_from + T / FPS,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
      }
    )
    start += T
  for path, table in (
    ("data/chunk-000/file-000.parquet", rows),
    ("meta/episodes/chunk-000/file-000.parquet", episodes),
  ):
    (root / path).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(table), root / path)
  tasks = {"task_index": list(range(len(TASKS))), "__index_level_0__": list(TASKS)}
  pq.write_table(pa.table(tasks), root / "meta" / "tasks.parquet")
  for i, frames in enumerate(wrist_files):
    write_mp4(root / f"videos/observation.images.wrist/chunk-000/file-{i:03d}.mp4", frames)
  write_mp4(root / "videos/observation.images.top/chunk-000/file-000.mp4", top)


def read_back(data_dir, name) -> list[dict]:
  rlds.import_tf()
  import tensorflow_datasets as tfds

  builder = tfds.builder_from_directory(str(data_dir / name / "1.0.1"))
  out = []
  for ep in tfds.as_numpy(builder.as_dataset(split="train", shuffle_files=False)):
    steps = list(ep["steps"])
    stack = lambda *path, steps=steps: np.stack([_get(s, path) for s in steps])
    out.append(
      {
        "wrist": stack("observation", "wrist_image_left").astype(int),
        "exterior": stack("observation", "exterior_image_1_left").astype(int),
        "pose": stack("observation", "cartesian_position"),
        "gripper": stack("observation", "gripper_position")[:, 0],
        "target": stack("action_dict", "cartesian_position"),
        "command": stack("action_dict", "gripper_position")[:, 0],
        "text": steps[0]["language_instruction"].decode(),
        "path": ep["episode_metadata"]["file_path"].decode(),
      }
    )
  return out


def _get(step, path):
  for key in path:
    step = step[key]
  return step


def test_convert_lerobot_v3(tmp_path, capsys):
  write_lerobot_v3(tmp_path / "so100_pick")
  argv = ["convert", "lerobot", str(tmp_path / "so100_pick"), "--data-dir", str(tmp_path)]
  assert cli.main([*argv, "--name", "demos"]) == 0
  printed = capsys.readouterr().out
  for line in (
    "image            <- observation.images.wrist",
    "exterior_image   <- observation.images.top",
    "pose             <- observation.state[0:6]  rotation euler_xyz",
    "gripper          <- observation.state[6]",
    "target_pose      <- action[0:6]",
    "gripper_command  <- action[6]",
    "wrote 3 episodes",
  ):
    assert line in printed, printed
  eps = read_back(tmp_path, "demos")
  assert [len(e["pose"]) for e in eps] == list(LENGTHS)
  start = 0
  for i, (ep, T) in enumerate(zip(eps, LENGTHS, strict=True)):
    s = state(i, T).astype(np.float64)
    np.testing.assert_allclose(ep["pose"], s[:, :6], atol=1e-6)
    np.testing.assert_allclose(ep["gripper"], s[:, 6], atol=1e-6)
    np.testing.assert_allclose(ep["target"][:-1], s[1:, :6] + 0.001, atol=1e-6)
    # every frame is the one of its own time: the third episode starts the second wrist file
    want = np.array([20 + 10 * (start + t) for t in range(T)])
    assert np.abs(ep["wrist"].mean(axis=(1, 2, 3)) - want).max() < 4
    want_top = np.array([20 + 10 * (20 - t) for t in range(T)])
    assert np.abs(ep["exterior"].mean(axis=(1, 2, 3)) - want_top).max() < 4
    assert ep["text"] == TASKS[i % 2] and ep["path"] == f"so100_pick/episode_{i:06d}"
    start += T


def test_lerobot_mapping_can_be_overridden_and_missing_fields_are_named(tmp_path, capsys):
  write_lerobot_v3(tmp_path / "ds")
  argv = ["convert", "lerobot", str(tmp_path / "ds"), "--dry-run"]
  assert cli.main([*argv, "--map", "image=observation.images.top"]) == 0
  out = capsys.readouterr().out
  assert "image            <- observation.images.top" in out
  assert "observation.state                        float32 [7] (x, y, z, roll" in out
  assert not (tmp_path / "demos").exists()
  info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
  info["features"]["observation.state"]["names"] = [f"joint_{i}" for i in range(7)]
  (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps(info))
  assert cli.main(argv) == 2
  err = capsys.readouterr().err
  assert "no source for pose, gripper was found by name" in err and "--map pose=KEY" in err


def quat_xyzw(rpy: np.ndarray) -> np.ndarray:
  """Extrinsic XYZ angles -> unit quaternions (x, y, z, w), independently of data/actions.py."""
  r, p, y = (rpy[:, i] / 2 for i in range(3))
  cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
  return np.stack(
    [
      sr * cp * cy - cr * sp * sy,
      cr * sp * cy + sr * cp * sy,
      cr * cp * sy - sr * sp * cy,
      cr * cp * cy + sr * sp * sy,
    ],
    1,
  )


def write_robomimic(path) -> dict:
  """data/demo_{0,1,2} with robosuite's names; demo_2 is left out of mask/train."""
  truth = {}
  with h5py.File(path, "w") as f:
    data = f.create_group("data")
    data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1})
    data.attrs["problem_info"] = json.dumps({"language_instruction": "lift the red cube"})
    for d, T in enumerate((4, 6, 5)):
      t = np.arange(T, dtype=np.float64)[:, None]
      rpy = np.concatenate([0.1 * t, 0.3 - 0.05 * t, 1.0 + 0.1 * t], 1)
      pos = np.concatenate([0.1 + 0.01 * t, -0.02 * t, 0.9 + 0 * t], 1)
      qpos = np.concatenate([0.04 - 0.01 * t, -(0.04 - 0.01 * t)], 1)
      acts = np.concatenate([np.zeros((T, 6)), np.where(t > 1, 1.0, -1.0)], 1)
      g = data.create_group(f"demo_{d}")
      g.attrs["num_samples"] = T
      g["actions"] = acts
      g["obs/robot0_eef_pos"] = pos
      g["obs/robot0_eef_quat"] = quat_xyzw(rpy)
      g["obs/robot0_gripper_qpos"] = qpos
      g["obs/robot0_eye_in_hand_image"] = np.stack([grey(5 * d + k) for k in range(T)])
      g["obs/agentview_image"] = np.zeros((T, 2 * H, 2 * W, 3), np.uint8)  # resized to wrist's
      truth[f"demo_{d}"] = (np.concatenate([pos, rpy], 1), qpos[:, 0] / -0.04 + 1, acts[:, 6])
    f["mask/train"] = np.array([b"demo_0", b"demo_1"])
  return truth


def test_convert_hdf5(tmp_path, capsys):
  truth = write_robomimic(tmp_path / "lift.hdf5")
  argv = ["convert", "hdf5", str(tmp_path / "lift.hdf5"), "--data-dir", str(tmp_path)]
  assert cli.main([*argv, "--name", "lift", "--filter-key", "train"]) == 0
  out = capsys.readouterr().out
  assert "pose             <- obs/robot0_eef_pos+obs/robot0_eef_quat  rotation quat_xyzw" in out
  assert "gripper_command  <- actions[-1]  open -1 -> 0, closed 1 -> 1" in out
  eps = read_back(tmp_path, "lift")
  assert [e["path"] for e in eps] == ["lift.hdf5/demo_0", "lift.hdf5/demo_1"]  # mask/train
  for d, ep in enumerate(eps):
    pose, grip, command = truth[f"demo_{d}"]
    np.testing.assert_allclose(ep["pose"], pose, atol=1e-5)
    np.testing.assert_allclose(ep["gripper"], grip, atol=1e-6)
    np.testing.assert_allclose(ep["command"], (command + 1) / 2, atol=1e-6)
    np.testing.assert_allclose(ep["target"][:-1], pose[1:], atol=1e-5)  # the next observed pose
    assert ep["text"] == "lift the red cube"
    want = [20 + 10 * (5 * d + k) for k in range(len(pose))]
    assert np.abs(ep["wrist"].mean(axis=(1, 2, 3)) - want).max() < 3  # JPEG of a flat grey
    assert ep["exterior"].shape[1:] == (H, W, 3)


def test_convert_npz_episodes_and_the_example(tmp_path, capsys):
  assert cli.main(["convert", "example", str(tmp_path / "eps")]) == 0
  argv = ["convert", "npz", str(tmp_path / "eps"), "--data-dir", str(tmp_path), "--name", "ex"]
  assert cli.main([*argv, "--episodes", "0:2"]) == 0
  eps = read_back(tmp_path, "ex")
  src = np.load(tmp_path / "eps" / "episode_001.npz")
  assert [e["path"] for e in eps] == ["episode_000.npz", "episode_001.npz"]
  np.testing.assert_allclose(eps[1]["pose"], src["cartesian_position"], atol=1e-6)
  assert eps[1]["text"] == "put the cube in the bowl"
  assert cli.main(argv) == 2  # the dataset exists: refused without --overwrite
  assert "already exists (hint: --overwrite replaces it)" in capsys.readouterr().err


def test_rotations_convert_to_droid_euler():
  rpy = np.array([[0.3, -0.4, 2.0], [0.0, 0.0, 0.0], [-1.0, 0.2, -3.0]])
  xyz = np.ones((3, 3))
  R = actions.euler_xyz_to_matrix(rpy)
  q = quat_xyzw(rpy)
  angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
  axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
  rotvec = axis / np.maximum(2 * np.sin(angle)[:, None], 1e-12) * angle[:, None]
  for rotation, rot in (
    ("quat_xyzw", q),
    ("quat_wxyz", np.roll(q, 1, axis=1)),
    ("axis_angle", rotvec),
    ("euler_xyz", rpy),
  ):
    out = convert.pose_to_droid(np.concatenate([xyz, rot], 1), rotation)
    np.testing.assert_allclose(actions.euler_xyz_to_matrix(out[:, 3:]), R, atol=1e-9)
    np.testing.assert_array_equal(out[:, :3], xyz)
  with pytest.raises(ValueError, match=r"needs \[T, 7\]"):
    convert.pose_to_droid(np.zeros((3, 6)), "quat_xyzw")


def test_convert_help_lists_every_format_with_an_example(capsys):
  with pytest.raises(SystemExit):
    cli.main(["convert", "--help"])
  out = capsys.readouterr().out
  for fmt in ("lerobot", "hdf5", "npz", "example"):
    assert f"controlvla convert {fmt} " in out


def test_lerobot_av1_videos_decode(tmp_path):
  """LeRobot encodes with SVT-AV1 by default; the fixture is such a file (12 frames, 32x24,
  10 fps, frame k a flat grey 20 + 10 k): the wrist frames of episodes 0 and 1."""
  write_lerobot_v3(tmp_path / "ds")
  fixture = pathlib.Path(__file__).parents[1] / "fixtures" / "lerobot_av1_12frames.mp4"
  video = tmp_path / "ds/videos/observation.images.wrist/chunk-000/file-000.mp4"
  video.write_bytes(fixture.read_bytes())
  ds = lerobot.LeRobotV3(tmp_path / "ds")
  eps = list(ds.episodes({"observation.images.wrist"}, slice(0, 2)))
  grey = np.concatenate([e.arrays["observation.images.wrist"] for e in eps]).mean(axis=(1, 2, 3))
  np.testing.assert_allclose(grey, 20 + 10 * np.arange(sum(LENGTHS[:2])), atol=3)
