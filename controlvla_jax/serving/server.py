"""The policy server: WebSocket + msgpack on one port, with GET /healthz over plain HTTP.

The event loop only moves bytes. Decoding and preprocessing run in the default thread pool and the
policy in one dedicated thread, so a slow request never stalls the other connections' I/O. Every
bad request gets an {"error": ...} reply and the connection keeps serving. Requests queued
together (from any connections) are served by one batched policy call (serving/batching.py), up
to the policy's largest compiled batch size.

Requests that carry `object_prompt` instead of masks (a server given `make_tracker`) get their
masks from a tracker of their connection's own (objects/tracker.py), created on the connection's
first such request and run in the policy thread, as the policy is.

Every refused request (a missing or wrong token, a message over the size limit, a bad message or
observation, a timeout) is one warning line, `refused kind=<kind> peer=<host:port> reason=<...>`,
and a count by kind that GET /metrics returns as JSON ({"served": n, "refused": {kind: n}}, served:
the requests answered with actions); an answered /healthz writes no line.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import hmac
import http
import json
import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

from websockets.asyncio.server import Request, Response, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from controlvla_client import wire
from controlvla_jax.serving import request as request_lib
from controlvla_jax.serving.batching import Batcher
from controlvla_jax.serving.policy import ServingPolicy
from controlvla_jax.serving.request import ModelInput, ObservationError, RequestError

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ServerConfig:
  host: str = "127.0.0.1"  # loopback unless told otherwise
  port: int = 8000  # 0 picks a free port
  token: str | None = None  # when set, the handshake needs "Authorization: Bearer <token>"
  max_message_bytes: int = 32 * 2**20  # larger requests get a MessageTooLarge error reply
  request_timeout_s: float = 30.0  # decode -> reply, queueing behind other requests included


class MessageTooLarge(ValueError):
  pass


def _error(kind: str, message: str) -> bytes:
  return wire.pack({"error": {"type": kind, "message": message}})


def _refused(counts: collections.Counter, kind: str, peer, reason: str) -> None:
  """One structured log line per refused request, and its count (served at /metrics)."""
  counts[kind] += 1
  reason = " ".join(reason.split())[:300]
  log.warning("refused kind=%s peer=%s reason=%r", kind, _peer(peer), reason)


def _peer(address) -> str:
  return f"{address[0]}:{address[1]}" if isinstance(address, tuple) and len(address) >= 2 else "-"


# Answered /healthz and /metrics polls log through this logger (INFO lines dropped), not
# websockets' server logger, which would write two lines per poll.
_POLLS = logging.getLogger(__name__ + ".polls")
_POLLS.setLevel(logging.WARNING)


def _quiet(connection: ServerConnection) -> None:
  connection.logger = connection.protocol.logger = _POLLS


@dataclasses.dataclass
class _Connection:
  """What the server keeps per connection: its object tracker, once one is needed."""

  tracker: Any = None


@dataclasses.dataclass
class _Job:
  """One request on its way to the policy thread: its ModelInput, or None while a prompted
  request waits for its masks; the reply's timing fields gathered on the way."""

  request: request_lib.Request
  inputs: ModelInput | None = None
  timing: dict[str, float] = dataclasses.field(default_factory=dict)


class PolicyServer:
  """Serves one `ServingPolicy` (already warmed up) to any number of connections.

  Args:
    make_tracker: builds one connection's `PromptTracker`; None refuses `object_prompt`.
  """

  def __init__(
    self,
    policy: ServingPolicy,
    config: ServerConfig = ServerConfig(),
    make_tracker: Callable[[], Any] | None = None,
  ):
    self.policy, self.config, self._make_tracker = policy, config, make_tracker
    self.batcher: Batcher | None = None  # the policy thread, started by `serve`
    self._metadata = wire.pack(policy.metadata)
    self._seeds = secrets.SystemRandom()
    self.refused: collections.Counter = collections.Counter()  # kind -> requests refused
    self.served = 0  # requests answered with actions

  def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
    path = request.path.split("?")[0]
    if path in ("/healthz", "/metrics"):
      _quiet(connection)
    if path == "/healthz":
      return connection.respond(http.HTTPStatus.OK, "ok\n")
    if path == "/metrics":
      counts = {"served": self.served, "refused": self.refused}
      return connection.respond(http.HTTPStatus.OK, json.dumps(counts) + "\n")
    if self.config.token is not None:
      given = request.headers.get("Authorization", "").encode()
      if not hmac.compare_digest(given, f"Bearer {self.config.token}".encode()):
        why = "wrong token" if given else "no token"
        _refused(self.refused, "Unauthorized", connection.remote_address, why)
        return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
    return None

  async def _handle(self, connection: ServerConnection) -> None:
    state = _Connection()
    try:
      await connection.send(self._metadata)
      async for message in connection:
        await connection.send(await self._reply(message, state, connection.remote_address))
    except ConnectionClosed:  # the client left (or sent more than the transport reads)
      pass

  async def _reply(self, message: bytes | str, state: _Connection, peer=None) -> bytes:
    start = time.perf_counter()
    try:
      if isinstance(message, str):
        raise wire.WireError("send binary msgpack frames, not text frames")
      if len(message) > self.config.max_message_bytes:
        raise MessageTooLarge(
          f"the request has {len(message)} bytes; the limit is {self.config.max_message_bytes}"
        )
      reply = await asyncio.wait_for(
        self._answer(message, start, state), self.config.request_timeout_s
      )
      self.served += 1
      return reply
    except (wire.WireError, RequestError, ObservationError, MessageTooLarge) as e:
      kind = {
        wire.WireError: "WireError",
        RequestError: "InvalidRequest",
        ObservationError: "InvalidObservation",
        MessageTooLarge: "MessageTooLarge",
      }[type(e)]
      _refused(self.refused, kind, peer, str(e))
      return _error(kind, str(e))
    except TimeoutError:
      _refused(self.refused, "Timeout", peer, f"no reply within {self.config.request_timeout_s} s")
      return _error("Timeout", f"no reply within {self.config.request_timeout_s} s")
    except Exception as e:  # a bug must not take the server down; the log has the traceback
      log.exception("request failed")
      return _error("InternalError", f"{type(e).__name__}: {e}")

  def _decode(self, message: bytes) -> _Job:
    """The thread pool's part of the chain: decode, check, and for a request with its masks the
    input transforms (a prompted one waits for its tracker, in the policy thread)."""
    request = self.policy.request(wire.unpack(message), lambda: self._seeds.randrange(2**32))
    if request.observation.needs_masks:
      if self._make_tracker is None:
        raise ObservationError(
          "this server has no segmenter for 'object_prompt': send "
          "'object_masks', or start it with --segmenter-provider grounded_sam2 "
          "--detector DIR --segmenter DIR"
        )
      return _Job(request)
    return _Job(request, self.policy.model_input(request.observation, request.prefix))

  def _track(self, job: _Job, state: _Connection) -> ModelInput:
    """A prompted request's masks from its connection's tracker, then its input transforms (in
    the policy thread)."""
    start = time.perf_counter()
    if state.tracker is None:
      state.tracker = self._make_tracker()
    obs = job.request.observation
    masks = state.tracker.update(obs.image, obs.object_prompt, obs.episode_start)
    job.timing["track_ms"] = (time.perf_counter() - start) * 1e3
    return self.policy.model_input(obs.with_masks(masks), job.request.prefix)

  def _serve_batch(self, jobs: list[tuple[_Job, _Connection]]) -> list[Any]:
    """The policy thread's work for requests queued together: masks from each prompted
    request's tracker, then one batched policy call. -> (reply, timing) or an exception per job."""
    results: list[Any] = [None] * len(jobs)
    ready: list[tuple[int, ModelInput]] = []
    for i, (job, state) in enumerate(jobs):
      try:
        ready.append((i, job.inputs if job.inputs is not None else self._track(job, state)))
      except Exception as e:  # this request fails; the others are served
        results[i] = e
    seeds = [jobs[i][0].request.seed for i, _ in ready]
    served = self.policy.infer_many([x for _, x in ready], seeds) if ready else []
    for (i, _), chunk in zip(ready, served, strict=True):
      timing = jobs[i][0].timing
      timing.update(infer_ms=chunk.infer_ms, batch=chunk.batch)
      results[i] = ({"actions": chunk.actions, "targets": chunk.targets}, timing)
    return results

  async def _answer(self, message: bytes, start: float, state: _Connection) -> bytes:
    job = await asyncio.to_thread(self._decode, message)
    reply, timing = await asyncio.wrap_future(self.batcher.submit((job, state)))
    timing["server_ms"] = (time.perf_counter() - start) * 1e3
    return wire.pack({**reply, "timing": timing})

  async def serve(self, stop: asyncio.Event, on_ready: Callable[[int], None] | None = None) -> None:
    """Listens until `stop` is set, then closes every connection (code 1001) and returns.

    Messages over twice `max_message_bytes` are not read at all: the transport closes the
    connection with code 1009, so no client can make the server buffer unbounded data.
    """
    self.batcher = Batcher(self._serve_batch, max(getattr(self.policy, "batch_sizes", (1,))))
    try:
      async with serve(
        self._handle,
        self.config.host,
        self.config.port,
        process_request=self._process_request,
        compression=None,
        max_size=2 * self.config.max_message_bytes,
      ) as server:
        if on_ready is not None:
          on_ready(server.sockets[0].getsockname()[1])
        await stop.wait()
    finally:
      self.batcher.close()


class ServerThread:
  """Runs a `PolicyServer` on its own event loop in a background thread (tests, notebooks)."""

  def __init__(self, server: PolicyServer):
    self.server = server
    self._ready = threading.Event()
    self._error: BaseException | None = None
    self._thread = threading.Thread(target=asyncio.run, args=(self._main(server),), daemon=True)
    self._thread.start()
    self._ready.wait()
    if self._error is not None:
      raise RuntimeError("the policy server failed to start") from self._error
    self.url = f"ws://{server.config.host}:{self.port}/"

  async def _main(self, server: PolicyServer) -> None:
    self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()

    def ready(port: int) -> None:
      self.port = port
      self._ready.set()

    try:
      await server.serve(self._stop, on_ready=ready)
    except BaseException as e:  # e.g. the port is taken: hand it to the starting thread
      self._error = e
      self._ready.set()
      raise

  def stop(self) -> None:
    self._loop.call_soon_threadsafe(self._stop.set)
    self._thread.join(timeout=30)
