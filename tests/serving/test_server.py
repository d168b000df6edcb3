"""Round trips against a real server on 127.0.0.1: metadata, actions, seeds, resizing, health."""

import concurrent.futures
import http.client

import numpy as np

from controlvla_client import PolicyClient
from controlvla_jax.data import actions as actions_lib, frames


def test_metadata_matches_the_config(server, cfg):
  with PolicyClient(server.url) as client:
    assert client.metadata == {
      "obs_horizon": cfg.obs_horizon,
      "action_horizon": cfg.action_horizon,
      "action_dim": cfg.action_dim,
      "image_size": [cfg.vision.image_size] * 2,
      "proprio_dim": cfg.proprio_dim,
      "proprio": "absolute",
      "frame_stride": 1,
      "num_objects": cfg.objects.num_objects,
      "uses_object_branch": True,
      "model": "tiny",
      "action_space": "relative_10d",
      "compute_dtype": "float32",
      "action_head": "diffusion",
      "sampling_steps": cfg.diffusion.inference_steps,
      "jpeg_quality": 0,
      "prefix_conditioning": "inference",
      "rtc_max_delay": 0,
    }


def test_round_trip_gives_an_unnormalized_float32_chunk(server, cfg, make_obs):
  with PolicyClient(server.url) as client:
    reply = client.infer(make_obs(), seed=1)
  actions = reply["actions"]
  assert actions.dtype == np.float32 and actions.shape == (cfg.action_horizon, cfg.action_dim)
  # Identity statistics: the sampler clips to [-1, 1], so the unnormalized actions stay there.
  assert np.isfinite(actions).all() and np.abs(actions).max() <= 1.0 + 1e-6
  assert 0 < reply["timing"]["infer_ms"] <= reply["timing"]["server_ms"]


def test_targets_are_the_actions_composed_with_the_query_pose(server, make_obs):
  obs = make_obs()
  obs["proprio"][-1] = [0.4, -0.1, 0.3, 1, 0, 0, 0, 0, -1, 0.5]  # a pose in front, tool down
  with PolicyClient(server.url) as client:
    reply = client.infer(obs, seed=1)
  want = actions_lib.relative_to_absolute(obs["proprio"][-1], reply["actions"], rotation="rot6d")
  np.testing.assert_allclose(reply["targets"], want, rtol=1e-5, atol=1e-6)
  assert not np.allclose(reply["targets"], reply["actions"])


def test_same_seed_same_actions_other_seed_other_actions(server, make_obs):
  with PolicyClient(server.url) as client:
    a = client.infer(make_obs(), seed=7)["actions"]
    b = client.infer(make_obs(), seed=7)["actions"]
    c = client.infer(make_obs(), seed=8)["actions"]
    d = client.infer(make_obs(seed=1), seed=7)["actions"]
  np.testing.assert_array_equal(a, b)
  assert not np.allclose(a, c) and not np.allclose(a, d)


def test_frames_get_the_pipelines_eval_transform_at_any_size(server, policy, cfg, make_obs):
  big = make_obs(size=(96, 128))
  image, masks = frames.eval_transform(
    big["image"], big["object_masks"], cfg.vision.image_size, crop_scale=0.95
  )
  prepared = policy.prepare(big)
  np.testing.assert_array_equal(prepared.image, image)
  np.testing.assert_array_equal(prepared.object_masks, masks)
  assert image.shape == (2, 64, 64, 3) and set(np.unique(masks)) <= {0, 1}
  with PolicyClient(server.url) as client:
    assert client.infer(big, seed=3)["actions"].shape == (16, 10)


def test_healthz_answers_200_over_plain_http(server):
  conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
  conn.request("GET", "/healthz")
  assert conn.getresponse().status == 200
  conn.close()
  with PolicyClient(server.url) as client:
    assert client.health()


def test_concurrent_clients_each_get_their_own_answers(server, make_obs):
  with PolicyClient(server.url) as client:
    expected = [client.infer(make_obs(seed=i), seed=i)["actions"] for i in range(4)]

  def worker(i):
    with PolicyClient(server.url) as client:
      return [client.infer(make_obs(seed=i), seed=i)["actions"] for _ in range(5)]

  with concurrent.futures.ThreadPoolExecutor(4) as pool:
    results = list(pool.map(worker, range(4)))
  for i, chunks in enumerate(results):
    for actions in chunks:
      np.testing.assert_array_equal(actions, expected[i])


def test_big_endian_proprio_gives_the_same_actions(server, make_obs):
  obs = make_obs()
  swapped = {**obs, "proprio": obs["proprio"].astype(">f4")}
  with PolicyClient(server.url) as client:
    np.testing.assert_array_equal(
      client.infer(obs, seed=2)["actions"], client.infer(swapped, seed=2)["actions"]
    )
