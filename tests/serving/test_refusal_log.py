"""The server's log: one structured line per refused request (token, size, bad observation), a
count per kind at /metrics, and no line per /healthz."""

import json
import logging
import urllib.request

import msgpack
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from controlvla_client import wire


def _get(port: int, path: str) -> str:
  with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=30) as r:
    return r.read().decode()


def test_every_refused_request_is_one_line_and_healthz_none(start_server, make_obs, caplog):
  caplog.set_level(logging.INFO)
  running = start_server(token="s3cret")
  for _ in range(3):
    assert _get(running.port, "/healthz") == "ok\n"
  with pytest.raises(InvalidStatus):
    connect(running.url, open_timeout=30).close()  # no token
  with connect(running.url, additional_headers={"Authorization": "Bearer s3cret"}) as ws:
    ws.recv()  # metadata
    ws.send(b"\0" * (running.server.config.max_message_bytes + 1))
    assert msgpack.unpackb(ws.recv())["error"]["type"] == "MessageTooLarge"
    obs = make_obs()
    obs["proprio"] = obs["proprio"][:, :1]
    ws.send(wire.pack({"observation": obs}))
    assert msgpack.unpackb(ws.recv())["error"]["type"] == "InvalidObservation"
    ws.send(wire.pack({"observation": make_obs()}))
    assert "actions" in wire.unpack(ws.recv())
  lines = [r.getMessage() for r in caplog.records]
  refused = [m for m in lines if m.startswith("refused ")]
  assert [m.split()[1] for m in refused] == [
    "kind=Unauthorized",
    "kind=MessageTooLarge",
    "kind=InvalidObservation",
  ], lines
  assert "reason='no token'" in refused[0] and "peer=127.0.0.1:" in refused[0]
  assert all("\n" not in m for m in refused)
  assert not [m for m in lines if "200" in m or "healthz" in m], lines
  counts = json.loads(_get(running.port, "/metrics"))
  assert counts["refused"] == {"Unauthorized": 1, "MessageTooLarge": 1, "InvalidObservation": 1}
  assert counts["served"] == 1
