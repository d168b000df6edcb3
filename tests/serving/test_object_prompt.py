"""Requests with `object_prompt` instead of masks: a tracker per connection, in the policy thread."""

import pathlib
import subprocess
import sys
import threading

import numpy as np
import pytest
from websockets.sync.client import connect

from controlvla_client import PolicyClient, ServerError, wire
from controlvla_jax.data import frames
from controlvla_jax.objects import masks as masks_lib, tracker as tracker_lib
from controlvla_jax.serving import server as serving_server

PROMPT = ["red cube", "blue bowl"]


class Halves(masks_lib.MaskProvider):
  """Object 0 is the frame's pixels above their mean, object 1 those below; logs its calls."""

  def __init__(self, log: list):
    self.log = log

  def start(self, first_frame, prompt):
    self.log.append(("start", tuple(prompt), threading.current_thread().name))

  def track(self, frame):
    self.log.append(("track", threading.current_thread().name))
    return expected_masks(frame)


def expected_masks(frame: np.ndarray) -> np.ndarray:
  grey = frame.mean(-1)
  return np.stack([grey > grey.mean(), grey <= grey.mean()]).astype(np.uint8)


class Recording:
  """The session's policy, keeping what reaches `infer_many` (the zero-initialized object branch of a
  fresh policy ignores masks, so actions alone would not show which masks were used)."""

  def __init__(self, inner):
    self.metadata, self.request, self.model_input = inner.metadata, inner.request, inner.model_input
    self._inner, self.seen = inner, []

  def infer_many(self, inputs, seeds):
    self.seen.extend(inputs)
    return self._inner.infer_many(inputs, seeds)


def served_masks(cfg, image: np.ndarray, masks: np.ndarray) -> np.ndarray:
  """What the policy must get for raw frames and masks: the pipeline's eval transform of both."""
  return frames.eval_transform(image, masks, cfg.vision.image_size, crop_scale=0.95)[1]


def prompted(obs: dict, **extra) -> dict:
  out = {k: v for k, v in obs.items() if k != "object_masks"}
  return {**out, "object_prompt": PROMPT, **extra}


@pytest.fixture(scope="module")
def log():
  return []


@pytest.fixture(scope="module")
def recording(policy):
  return Recording(policy)


@pytest.fixture(scope="module")
def tracking_server(recording, log):
  made = []

  def make_tracker():
    made.append(tracker_lib.PromptTracker(Halves(log)))
    return made[-1]

  config = serving_server.ServerConfig(port=0)
  running = serving_server.ServerThread(
    serving_server.PolicyServer(recording, config, make_tracker)
  )
  running.made = made
  yield running
  running.stop()


def test_without_a_segmenter_a_prompt_gets_a_clear_error(server, make_obs):
  with PolicyClient(server.url) as client:
    with pytest.raises(ServerError, match="--segmenter-provider") as info:
      client.infer(prompted(make_obs()))
    assert info.value.type == "InvalidObservation"
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)  # still serving


def test_the_policy_gets_the_trackers_masks(tracking_server, recording, cfg, make_obs):
  obs, later = make_obs(seed=3), make_obs(seed=6)["image"][1]
  first = expected_masks(obs["image"][1])  # the prompted newest frame's, for both frames
  slid = np.stack([obs["image"][1], later])
  with PolicyClient(tracking_server.url) as client:
    reply = client.infer(prompted(obs), seed=5)
    client.infer(prompted({**obs, "image": slid}), seed=5)
    with_masks = client.infer({**obs, "object_masks": np.stack([first, first])}, seed=5)
  got = [p.object_masks for p in recording.seen[-3:]]
  np.testing.assert_array_equal(got[0], served_masks(cfg, obs["image"], np.stack([first, first])))
  np.testing.assert_array_equal(
    got[1], served_masks(cfg, slid, np.stack([first, expected_masks(later)]))
  )
  np.testing.assert_array_equal(got[2], got[0])
  assert got[0][:, 0].any() and (got[0][:, 0] != got[1][:, 0]).any()
  np.testing.assert_array_equal(reply["actions"], with_masks["actions"])
  assert 0 < reply["timing"]["track_ms"] < reply["timing"]["server_ms"]
  assert "track_ms" not in with_masks["timing"]


def test_one_tracker_per_connection_in_the_policy_thread(tracking_server, log, make_obs):
  log.clear()
  a, b = make_obs(seed=1), make_obs(seed=2)
  slide = lambda obs, new: {**obs, "image": np.stack([obs["image"][1], new["image"][1]])}
  before = len(tracking_server.made)
  with PolicyClient(tracking_server.url) as one, PolicyClient(tracking_server.url) as two:
    one.infer(prompted(a))  # each connection's first request starts an episode
    two.infer(prompted(a))
    one.infer(prompted(slide(a, b)))  # one new frame: tracked, not started again
    one.infer(prompted(slide(a, b), episode_start=True))
  assert len(tracking_server.made) == before + 2
  assert [entry[0] for entry in log] == ["start", "track"] * 2 + ["track", "start", "track"]
  assert {entry[-1] for entry in log} == {"policy"}  # the policy thread, not the event loop
  assert log[0][1] == tuple(PROMPT)


def test_bad_prompts_get_errors_and_the_connection_keeps_serving(tracking_server, make_obs):
  obs = make_obs()
  cases = {
    "one name": prompted(obs, object_prompt=PROMPT[:1]),
    "not a list": prompted(obs, object_prompt="red cube, blue bowl"),
    "not str": prompted(obs, object_prompt=["red cube", 7]),
    "a dot": prompted(obs, object_prompt=["red cube.", "blue bowl"]),
    "empty name": prompted(obs, object_prompt=["  ", "blue bowl"]),
    "masks and prompt": {**obs, "object_prompt": PROMPT},
    "episode_start not bool": prompted(obs, episode_start=1),
    "episode_start with masks": {**obs, "episode_start": True},
  }
  with connect(tracking_server.url, compression=None, proxy=None, max_size=2**22) as ws:
    ws.recv(timeout=10)
    for name, observation in cases.items():
      ws.send(wire.pack({"observation": observation, "seed": 0}))
      reply = wire.unpack(ws.recv(timeout=10))
      assert reply.get("error", {}).get("type") == "InvalidObservation", (name, reply)
      ws.send(wire.pack({"observation": prompted(obs), "seed": 0}))
      assert wire.unpack(ws.recv(timeout=10))["actions"].shape == (16, 10), name


def test_grounded_sam2_behind_the_server(policy, cfg, make_obs, tmp_path):
  pytest.importorskip("transformers")
  import torch

  from controlvla_jax.objects import grounded_sam2

  before = torch.get_num_threads()
  torch.set_num_threads(1)
  try:
    dirs = grounded_sam2.save_tiny(tmp_path)
    make = tracker_lib.grounded_sam2_factory(*dirs, box_threshold=0.0)
    obs = make_obs(seed=4, size=(48, 64))
    offline = grounded_sam2.GroundedSam2Provider.from_dirs(*dirs, box_threshold=0.0)
    offline.start(obs["image"][-1], PROMPT)  # the tracker prompts the newest frame
    masks = np.stack([offline.track(obs["image"][-1])] * 2)
    recording = Recording(policy)
    running = serving_server.ServerThread(
      serving_server.PolicyServer(recording, serving_server.ServerConfig(port=0), make)
    )
    try:
      with PolicyClient(running.url) as client:
        assert client.infer(prompted(obs), seed=1)["actions"].shape == (16, 10)
    finally:
      running.stop()
  finally:
    torch.set_num_threads(before)
  assert masks.any()
  np.testing.assert_array_equal(
    recording.seen[0].object_masks, served_masks(cfg, obs["image"], masks)
  )


def test_the_server_and_pipeline_import_no_torch():
  check = """
import importlib.abc, sys
class Refuse(importlib.abc.MetaPathFinder):
  def find_spec(self, name, path=None, target=None):
    if name.split(".")[0] in ("torch", "transformers"):
      raise ImportError(name)
sys.meta_path.insert(0, Refuse())
import controlvla_jax.serving.server, controlvla_jax.objects.tracker, controlvla_jax.data.pipeline
import controlvla_jax.objects.extract, controlvla_jax.commands.masks, controlvla_jax.commands.serve
print("ok")
"""
  root = pathlib.Path(__file__).resolve().parents[2]
  out = subprocess.run(
    [sys.executable, "-c", check], cwd=root, capture_output=True, text=True, timeout=120
  )
  assert out.stdout.strip() == "ok", out.stderr[-2000:]
