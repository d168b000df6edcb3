"""The client gives up with a clear error when nothing listens."""

import socket

import pytest

from controlvla_client import PolicyClient


def test_nothing_listening_raises_connection_error_after_the_retries():
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  waits = []
  with pytest.raises(ConnectionError, match="after 3 attempts"):
    PolicyClient(
      f"ws://127.0.0.1:{port}/", retries=2, retry_delay=0.1, timeout=1.0, sleep=waits.append
    )
  assert waits == [0.1, 0.1]  # two pauses between three attempts, none after the last
