"""Token, per-request timeout, a free event loop during inference, and SIGTERM shutdown."""

import http.client
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest

from controlvla_client import AuthenticationError, PolicyClient, ServerError


class SlowPolicy:
  """The session's policy, but sleeping `delay` seconds in `infer` for the instruction "slow"."""

  def __init__(self, inner, delay: float):
    self.metadata, self.prepare = inner.metadata, inner.prepare
    self._inner, self.delay = inner, delay

  def infer(self, prepared, seed):
    if prepared["instruction"] == "slow":
      time.sleep(self.delay)
    return self._inner.infer(prepared, seed)


def test_token_is_required_when_set(start_server, make_obs):
  server = start_server(token="s3cret")
  for token in (None, "wrong", "s3cre", "s3cret2"):
    with pytest.raises(AuthenticationError):
      PolicyClient(server.url, token=token, retries=0)
  with PolicyClient(server.url, token="s3cret") as client:
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)
    assert client.health()  # /healthz needs no token


def test_a_slow_request_times_out_and_the_server_recovers(policy, start_server, make_obs):
  server = start_server(SlowPolicy(policy, delay=0.6), request_timeout_s=0.3)
  with PolicyClient(server.url) as client:
    with pytest.raises(ServerError) as info:
      client.infer({**make_obs(), "instruction": "slow"})
    assert info.value.type == "Timeout"
    time.sleep(0.5)  # the timed-out call still holds the policy thread until it returns
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)


def test_inference_does_not_block_the_event_loop(policy, start_server, make_obs):
  server = start_server(SlowPolicy(policy, delay=1.5))
  def slow_request():
    with PolicyClient(server.url) as client:
      client.infer({**make_obs(), "instruction": "slow"})

  slow = threading.Thread(target=slow_request)
  slow.start()
  time.sleep(0.2)  # the slow request is now in the policy thread
  start = time.perf_counter()
  conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
  conn.request("GET", "/healthz")
  assert conn.getresponse().status == 200
  with PolicyClient(server.url) as other:
    assert other.metadata["action_horizon"] == 16
  assert time.perf_counter() - start < 0.5 and slow.is_alive()
  slow.join()


def _read_lines(stream, lines: queue.Queue) -> None:
  for line in stream:
    lines.put(line)


def test_cli_server_answers_then_shuts_down_cleanly_on_sigterm():
  env = {**os.environ, "JAX_PLATFORMS": "cpu",
         "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir),
         "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
  proc = subprocess.Popen(
      [sys.executable, "-m", "controlvla_jax.cli", "serve", "--config", "tiny", "--random-init",
       "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
  lines: queue.Queue = queue.Queue()
  reader = threading.Thread(target=_read_lines, args=(proc.stdout, lines), daemon=True)
  reader.start()
  try:
    url, seen = None, []
    while url is None:
      seen.append(lines.get(timeout=60))
      url = (m := re.search(r"serving tiny on (ws://127\.0\.0\.1:\d+/)", seen[-1])) and m.group(1)
    client = PolicyClient(url, retries=0)
    assert client.metadata["uses_object_branch"] is False and client.metadata["num_objects"] == 0
    r = np.random.default_rng(0)
    obs = {"image": r.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8),
           "proprio": np.zeros((2, 10), np.float32), "instruction": "open the drawer"}
    assert client.infer(obs)["actions"].shape == (16, 10)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    with pytest.raises(ConnectionError):
      client.infer(obs)  # the connection was closed and nothing listens any more
  finally:
    if proc.poll() is None:
      proc.kill()
  reader.join(timeout=10)
  output = "".join(seen) + "".join(lines.get() for _ in range(lines.qsize()))
  assert "server stopped" in output, output


def test_a_late_reply_raises_timeout_and_the_client_reconnects(policy, start_server, make_obs):
  server = start_server(SlowPolicy(policy, delay=0.8))
  with PolicyClient(server.url, timeout=0.3) as client:
    with pytest.raises(TimeoutError):
      client.infer({**make_obs(), "instruction": "slow"})
    time.sleep(0.6)  # until the policy thread is free again
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)


def test_the_client_retries_until_the_server_is_up(policy, start_server, make_obs):
  with socket.socket() as s:  # a port that is free now
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  threading.Timer(0.5, lambda: start_server(port=port)).start()
  start = time.perf_counter()
  with PolicyClient(f"ws://127.0.0.1:{port}/", retries=40, retry_delay=0.05) as client:
    assert time.perf_counter() - start >= 0.4
    assert client.infer(make_obs(), seed=0)["actions"].shape == (16, 10)
