"""Token, per-request timeout, a free event loop during inference, and SIGTERM shutdown."""

import http.client
import re
import socket
import threading

import numpy as np
import pytest

from controlvla_client import AuthenticationError, PolicyClient, ServerError


class BlockingPolicy:
  """The session's policy, but a batch with the instruction "slow" waits until `release` is set.

  `entered` is set once such a request is in the policy thread and `done` once it has returned, so
  a test knows when the thread is busy or free without sleeping.
  """

  def __init__(self, inner):
    self.metadata, self.request, self.model_input = inner.metadata, inner.request, inner.model_input
    self._inner = inner
    self.entered, self.release, self.done = threading.Event(), threading.Event(), threading.Event()

  def infer_many(self, inputs, seeds):
    if all(p.instruction != "slow" for p in inputs):
      return self._inner.infer_many(inputs, seeds)
    self.entered.set()
    assert self.release.wait(timeout=600), "the test never released the policy"
    try:
      return self._inner.infer_many(inputs, seeds)
    finally:
      self.done.set()


@pytest.fixture
def blocking(policy):
  """A `BlockingPolicy`, released at the end of the test whatever happened."""
  wrapped = BlockingPolicy(policy)
  yield wrapped
  wrapped.release.set()


def test_token_is_required_when_set(start_server, make_obs):
  server = start_server(token="s3cret")
  for token in (None, "wrong", "s3cre", "s3cret2"):
    with pytest.raises(AuthenticationError):
      PolicyClient(server.url, token=token, retries=0)
  with PolicyClient(server.url, token="s3cret") as client:
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)
    assert client.health()  # /healthz needs no token


def test_a_slow_request_times_out_and_the_server_recovers(blocking, start_server, make_obs):
  server = start_server(blocking, request_timeout_s=0.3)
  with PolicyClient(server.url) as client:
    with pytest.raises(ServerError) as info:
      client.infer({**make_obs(), "instruction": "slow"})
    assert info.value.type == "Timeout" and not blocking.release.is_set()
    blocking.release.set()  # the timed-out call held the policy thread until now
    assert blocking.done.wait(timeout=600)
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)


def test_inference_does_not_block_the_event_loop(blocking, start_server, make_obs):
  server = start_server(blocking)

  def slow_request():
    with PolicyClient(server.url) as client:
      client.infer({**make_obs(), "instruction": "slow"})

  slow = threading.Thread(target=slow_request)
  slow.start()
  assert blocking.entered.wait(timeout=600)  # the slow request holds the policy thread
  conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
  conn.request("GET", "/healthz")
  assert conn.getresponse().status == 200
  with PolicyClient(server.url) as other:
    assert other.metadata["action_horizon"] == 16
  # Both answers came while the policy thread was still blocked: the event loop was free.
  assert slow.is_alive() and not blocking.release.is_set()
  blocking.release.set()
  slow.join()


def test_cli_server_answers_then_shuts_down_cleanly_on_sigterm(cli_server):
  server = cli_server("--config", "tiny", "--random-init")
  url = server.url()
  assert re.fullmatch(r"ws://127\.0\.0\.1:\d+/", url), url
  client = PolicyClient(url, retries=0)
  assert client.metadata["uses_object_branch"] is False and client.metadata["num_objects"] == 0
  r = np.random.default_rng(0)
  obs = {
    "image": r.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8),
    "proprio": np.zeros((2, 10), np.float32),
    "instruction": "open the drawer",
  }
  assert client.infer(obs)["actions"].shape == (16, 10)
  assert server.stop() == 0, server.output()
  with pytest.raises(ConnectionError):
    client.infer(obs)  # the connection was closed and nothing listens any more
  assert "server stopped" in server.output(), server.output()


def test_a_late_reply_raises_timeout_and_the_client_reconnects(blocking, start_server, make_obs):
  server = start_server(blocking)
  with PolicyClient(server.url, timeout=0.3) as client:
    with pytest.raises(TimeoutError):
      client.infer({**make_obs(), "instruction": "slow"})
    blocking.release.set()
    assert blocking.done.wait(timeout=600)  # the late request has finished
    client.timeout = 30.0  # only the late reply was meant to time out
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)


def test_the_client_retries_until_the_server_is_up(start_server, make_obs):
  with socket.socket() as s:  # a port that is free now
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  waits = []

  def wait(seconds):  # the server comes up during the client's second pause
    waits.append(seconds)
    if len(waits) == 2:
      start_server(port=port)

  with PolicyClient(f"ws://127.0.0.1:{port}/", retries=40, retry_delay=0.05, sleep=wait) as client:
    assert waits == [0.05, 0.05]  # two refused attempts, then the third connected
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)
