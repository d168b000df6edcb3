"""A synchronous robot-side client of the policy server (NumPy, msgpack and websockets only)."""

from __future__ import annotations

import contextlib
import http.client
import time
import urllib.parse
from typing import Any, Callable

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from controlvla_client import wire


class ServerError(RuntimeError):
  """The server answered a request with {"error": {"type", "message"}}."""

  def __init__(self, kind: str, message: str):
    super().__init__(f"{kind}: {message}")
    self.type = kind  # "InvalidObservation", "Timeout", ...: the wire format's error types
    self.message = message


class AuthenticationError(ConnectionError):
  """The server refused the handshake with HTTP 401: the token is missing or wrong."""


class PolicyClient:
  """One WebSocket connection to a policy server; reconnects (and resends once) if it drops.

  Usage:
    with PolicyClient("ws://127.0.0.1:8000/", token=None) as client:
      reply = client.infer({"image": img_ToxHxWx3, "proprio": p_ToxD, "instruction": "..."})
      actions_TaxDa = reply["actions"]

  Args:
    url: the server's ws:// (or wss://) address.
    token: the shared token, sent as "Authorization: Bearer <token>"; None when the server has none.
    timeout: seconds allowed for opening the connection and for each reply.
    retries: further connection attempts after a failed one (connection refused, timeout).
    retry_delay: seconds between attempts.
    sleep: waits `retry_delay` between attempts (a test passes its own to count the waits).
  """

  def __init__(
    self,
    url: str = "ws://127.0.0.1:8000/",
    token: str | None = None,
    timeout: float = 10.0,
    retries: int = 5,
    retry_delay: float = 1.0,
    *,
    sleep: Callable[[float], None] = time.sleep,
  ):
    self.url, self.timeout = url, timeout
    self._token, self._retries, self._retry_delay, self._sleep = token, retries, retry_delay, sleep
    self._ws: ClientConnection | None = None
    self._stack = contextlib.ExitStack()
    self.metadata: dict[str, Any] = {}
    self._connect()

  def _connect(self) -> None:
    headers = {"Authorization": f"Bearer {self._token}"} if self._token is not None else None
    for attempt in range(self._retries + 1):
      try:
        # No proxy: a robot talks to its policy server directly; no compression: it costs more
        # CPU than it saves on camera frames.
        stack = contextlib.ExitStack()  # websockets >= 16 wants connect() used as a context
        ws = stack.enter_context(
          connect(
            self.url,
            additional_headers=headers,
            compression=None,
            open_timeout=self.timeout,
            proxy=None,
            max_size=2**24,
          )
        )
        try:
          self.metadata = self._decode(ws.recv(timeout=self.timeout))
        except BaseException:
          stack.close()
          raise
        self._ws, self._stack = ws, stack
        return
      except InvalidStatus as e:
        if e.response.status_code == 401:
          raise AuthenticationError(f"{self.url} refused the token (HTTP 401)") from e
        error = e
      except (OSError, TimeoutError, InvalidHandshake, ConnectionClosed) as e:
        error = e
      if attempt < self._retries:
        self._sleep(self._retry_delay)
    raise ConnectionError(
      f"could not connect to {self.url} after {self._retries + 1} attempts: "
      f"{type(error).__name__}: {error}"
    ) from error

  @staticmethod
  def _decode(payload: bytes | str) -> dict:
    if not isinstance(payload, bytes):
      raise wire.WireError("the server sent a text frame; the protocol uses binary msgpack frames")
    message = wire.unpack(payload)
    if not isinstance(message, dict):
      raise wire.WireError(f"expected a msgpack map from the server, got {type(message).__name__}")
    return message

  def _round_trip(self, payload: bytes) -> dict:
    if self._ws is None:
      self._connect()
    try:
      self._ws.send(payload)
      return self._decode(self._ws.recv(timeout=self.timeout))
    except TimeoutError:
      self.close()  # a late reply would be taken for the next request's: start afresh
      raise TimeoutError(f"no reply from {self.url} within {self.timeout} s") from None

  def infer(
    self,
    observation: dict[str, Any],
    seed: int | None = None,
    *,
    action_prefix: np.ndarray | None = None,
    prefix_mode: str | None = None,
    prefix_frozen: int | None = None,
  ) -> dict[str, Any]:
    """Sends one observation and returns the reply.

    Args:
      observation: {"image": uint8 [T_o, H, W, 3], "proprio": float32 [T_o, D_p],
        "instruction": str, and "object_masks": uint8 [T_o, N, H, W] when
        metadata["uses_object_branch"]}.
      seed: same seed and inputs give the same actions; None lets the server draw one.
      action_prefix: float32 [d, D_a], 0 < d < T_a: the actions the robot will execute for the
        times of the reply's actions[0:d], in the reply's units (relative to this request's
        latest pose); the reply continues them (docs/wire_format.md).
      prefix_mode: "soft" (the server's default: guidance) or "hard" (kept exactly).
      prefix_frozen: soft mode: how many of the prefix actions the robot will surely execute
        (weight 1; the rest decays); the server's default is all d.

    Returns:
      {"actions": float32 [T_a, D_a] (unnormalized), "targets": float32 [T_a, D_a] (absolute),
       "timing": {"infer_ms", "server_ms", "batch"}}.

    Raises:
      ServerError: the server refused the request; the connection stays usable.
      TimeoutError: no reply within `timeout`; the next call reconnects.
      ConnectionError: the server is gone (after the reconnection attempts).
    """
    request: dict[str, Any] = {"observation": observation}
    if seed is not None:
      request["seed"] = int(seed)
    if action_prefix is not None:
      request["action_prefix"] = np.asarray(action_prefix, np.float32)
    if prefix_mode is not None:
      request["prefix_mode"] = prefix_mode
    if prefix_frozen is not None:
      request["prefix_frozen"] = int(prefix_frozen)
    payload = wire.pack(request)
    try:
      reply = self._round_trip(payload)
    except ConnectionClosed:  # the server is stateless, so resending after a reconnect is safe
      self.close()
      try:
        reply = self._round_trip(payload)
      except ConnectionClosed as e:
        self.close()
        raise ConnectionError(f"{self.url} closed the connection twice on one request ({e})") from e
    if "error" in reply:
      err = reply["error"]
      raise ServerError(str(err.get("type", "Error")), str(err.get("message", "")))
    if not isinstance(reply.get("actions"), np.ndarray):
      raise wire.WireError(f"a reply without actions: keys {sorted(reply)}")
    return reply

  def health(self) -> bool:
    """True when GET /healthz on the server's port answers 200."""
    parts = urllib.parse.urlsplit(self.url)
    conn_cls = http.client.HTTPSConnection if parts.scheme == "wss" else http.client.HTTPConnection
    conn = conn_cls(
      parts.hostname, parts.port or (443 if parts.scheme == "wss" else 80), timeout=self.timeout
    )
    try:
      conn.request("GET", "/healthz")
      return conn.getresponse().status == 200
    except OSError:
      return False
    finally:
      conn.close()

  def close(self) -> None:
    self._stack.close()  # closes the connection, if any
    self._ws = None

  def __enter__(self) -> PolicyClient:
    return self

  def __exit__(self, *exc) -> None:
    self.close()
