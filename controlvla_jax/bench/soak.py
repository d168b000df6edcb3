"""Soak test of the policy server: `controlvla serve` in a subprocess on 127.0.0.1, N concurrent
clients (controlvla_client.PolicyClient) sending requests back to back for a duration, a share of
them bad (in turn: a wrong token, a message over the size limit, a bad observation).

  controlvla bench --only soak                                   # 8 clients, 10 minutes
  controlvla bench --only soak --soak-clients 2 --soak-s 10      # a smoke run

What it reports (`run` -> a dict, `table` -> lines): requests answered and refused, errors (a
good request that failed, or a bad one not refused with its kind), p50/p99 round trip per time
window, and the server's resident memory at the start, per window and at the end. What it checks
(`failures`: empty when all hold): no errors; the refusals the server counts at GET /metrics, and
its `refused kind=` log lines, equal what the clients sent, kind by kind; the answered requests at
/metrics equal the clients' count; no log line for the /healthz polls (one a second, as a load
balancer's); the memory grows by at most `max_rss_growth_mb` between the first and the last sample.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import secrets
import threading
import time
import urllib.request

import numpy as np

from controlvla_client import AuthenticationError, PolicyClient, ServerError
from controlvla_jax.bench.serving import observation, start_server, stop_server
from controlvla_jax.bench.timing import load_average

BAD_KINDS = ("Unauthorized", "MessageTooLarge", "InvalidObservation")


@dataclasses.dataclass(frozen=True)
class SoakConfig:
  clients: int = 8  # concurrent connections, each sending requests back to back
  duration_s: float = 600.0  # from the end of the warm-up
  window_s: float = 60.0  # latency and memory are reported per window of this length
  bad_fraction: float = 0.05  # share of requests that are bad: every 1 / bad_fraction-th one,
  # its kind the next of BAD_KINDS (each client starting at another), so every kind is sent
  max_message_mb: float = 1.0  # the server's limit; an oversize request is 1.25 times it
  max_rss_growth_mb: float = 64.0  # allowed growth of the server's RSS, first to last sample
  poll_s: float = 1.0  # one /healthz poll and one RSS sample this often
  serve_args: tuple[str, ...] = ("--config", "tiny", "--random-init")
  seed: int = 0


@dataclasses.dataclass
class _Sent:
  """One request as a client saw it: when it ended (s after the start), its round trip, and its
  outcome: "ok", the refusal's kind, or "error: ..."."""

  t: float
  ms: float
  outcome: str
  expected: str


def rss_mb(pid: int) -> float:
  """The resident memory of process `pid` (Linux /proc), MiB."""
  with open(f"/proc/{pid}/status") as f:
    for line in f:
      if line.startswith("VmRSS:"):
        return int(line.split()[1]) / 1024
  raise RuntimeError(f"no VmRSS for process {pid}")


_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback: no proxy


def _get(url: str, path: str, timeout: float):
  return _DIRECT.open(url.replace("ws://", "http://", 1).rstrip("/") + path, timeout=timeout)


def get_json(url: str, path: str) -> dict:
  with _get(url, path, 30) as r:
    return json.loads(r.read())


def oversize(meta: dict, limit_bytes: int) -> dict:
  """An observation whose message is between the limit and twice it: refused with an error
  reply (MessageTooLarge), not cut off by the transport (over twice the limit)."""
  obs = observation(meta, 0)
  side = int(np.sqrt(1.25 * limit_bytes / (3 * len(obs["image"])))) + 1
  obs["image"] = np.zeros((len(obs["image"]), side, side, 3), np.uint8)
  return obs


def _one(client: PolicyClient, expected: str, requests: dict, url: str, seed: int) -> str:
  """Sends one request of the `expected` kind; -> its outcome."""
  if expected == "Unauthorized":
    try:
      PolicyClient(url, token="not-the-token", retries=0).close()
    except AuthenticationError:
      return "Unauthorized"
    return "error: a wrong token was let in"
  try:
    reply = client.infer(requests[expected], seed=seed)
  except ServerError as e:
    return e.type
  shape = (client.metadata["action_horizon"], client.metadata["action_dim"])
  return "ok" if reply["actions"].shape == shape else f"error: actions {reply['actions'].shape}"


def kind_of(n: int, every: int, index: int) -> str:
  """What client `index` sends as its n-th request (from 1): every `every`-th is bad, of the
  next kind in BAD_KINDS (each client starting at another)."""
  if not every or n % every:
    return "ok"
  return BAD_KINDS[(n // every + index) % len(BAD_KINDS)]


def client_loop(url: str, token: str, cfg: SoakConfig, index: int, t0: float, end: float):
  """One client's requests until `end` (perf_counter): a list of _Sent."""
  rng, sent = np.random.default_rng([cfg.seed, index]), []
  every = round(1 / cfg.bad_fraction) if cfg.bad_fraction > 0 else 0
  with PolicyClient(url, token=token, timeout=60) as client:
    good = observation(client.metadata, index)
    requests = {
      "ok": good,
      "InvalidObservation": {**good, "proprio": good["proprio"][:, :1]},
      "MessageTooLarge": oversize(client.metadata, int(cfg.max_message_mb * 2**20)),
    }
    while (start := time.perf_counter()) < end:
      expected = kind_of(len(sent) + 1, every, index)
      try:
        outcome = _one(client, expected, requests, url, int(rng.integers(2**31)))
      except Exception as e:  # count every failure, whatever its kind
        outcome = f"error: {type(e).__name__}: {e}"
      now = time.perf_counter()
      sent.append(_Sent(now - t0, (now - start) * 1e3, outcome, expected))
  return sent


def healthy(url: str) -> bool:
  try:
    with _get(url, "/healthz", 10) as r:
      return r.status == 200
  except OSError:
    return False


def _monitor(url: str, pid: int, stop: threading.Event, every_s: float, t0: float, out: list):
  """(t, rss_mb, /healthz answered, load average) every `every_s` until `stop`."""
  while not stop.wait(every_s):
    out.append((time.perf_counter() - t0, rss_mb(pid), healthy(url), load_average()))


def windows(sent: list[_Sent], samples: list, window_s: float, duration_s: float) -> list[dict]:
  """Per window: answered requests, refusals, errors, p50/p99 of the answered ones' round trip
  (ms), the server's RSS and the machine's load average at the window's last sample (the last
  window also holds the requests that ended after `duration_s`)."""
  out, count = [], max(1, int(np.ceil(duration_s / window_s)))
  for w in range(count):
    lo, hi = w * window_s, ((w + 1) * window_s if w < count - 1 else np.inf)
    got = [s for s in sent if lo <= s.t < hi]
    ms = [s.ms for s in got if s.outcome == "ok"]
    last = [s for s in samples if lo <= s[0] < hi][-1:]
    out.append(
      {
        "t_s": min(hi, duration_s),
        "requests": len(ms),
        "refused": sum(s.outcome in BAD_KINDS for s in got),
        "errors": sum(s.outcome.startswith("error") for s in got),
        "p50_ms": float(np.percentile(ms, 50)) if ms else None,
        "p99_ms": float(np.percentile(ms, 99)) if ms else None,
        "rss_mb": last[0][1] if last else None,
        "load": last[0][3] if last else None,
      }
    )
  return out


def run(cfg: SoakConfig, log=print) -> dict:
  """Starts the server, soaks it, stops it: the figures and checks (see the module doc)."""
  token, output = secrets.token_hex(8), []
  serve = [*cfg.serve_args, "--token", token, "--max-message-mb", str(cfg.max_message_mb)]
  proc, url = start_server(serve, output=output)
  try:
    result = _soak(cfg, url, token, proc.pid, log)
    result["metrics"] = get_json(url, "/metrics")
  finally:
    stop_server(proc)
  deadline = time.monotonic() + 30  # the last lines may still be in the pipe
  while "server stopped" not in "".join(output[-3:]) and time.monotonic() < deadline:
    time.sleep(0.1)
  result["log"] = log_counts(output)
  result["failures"] = failures(result, cfg)
  return result


def _soak(cfg: SoakConfig, url: str, token: str, pid: int, log) -> dict:
  with PolicyClient(url, token=token, timeout=60) as warm:  # every batch size compiled already
    for i in range(3):
      warm.infer(observation(warm.metadata, 0), seed=i)
  t0, samples, stop = time.perf_counter(), [], threading.Event()
  rss_start, load_start = rss_mb(pid), load_average()
  monitor = threading.Thread(target=_monitor, args=(url, pid, stop, cfg.poll_s, t0, samples))
  monitor.start()
  log(f"soak: {cfg.clients} clients for {cfg.duration_s:.0f} s, load {load_start:.1f}")
  with concurrent.futures.ThreadPoolExecutor(cfg.clients) as pool:
    end = t0 + cfg.duration_s
    futures = [pool.submit(client_loop, url, token, cfg, i, t0, end) for i in range(cfg.clients)]
    sent = [s for f in futures for s in f.result()]
  stop.set()
  monitor.join()
  ms = [s.ms for s in sent if s.outcome == "ok"]
  return {
    "clients": cfg.clients,
    "duration_s": cfg.duration_s,
    "wall_s": time.perf_counter() - t0,
    "bad_fraction": cfg.bad_fraction,
    "load_start": load_start,
    "load_end": load_average(),
    "requests": len(ms) + 3,  # with the warm-up's
    "refused": {k: sum(s.outcome == k for s in sent) for k in BAD_KINDS},
    "errors": [f"{s.expected}: {s.outcome}" for s in sent if s.outcome != s.expected],
    "p50_ms": float(np.percentile(ms, 50)) if ms else None,
    "p99_ms": float(np.percentile(ms, 99)) if ms else None,
    "rss_start_mb": rss_start,
    "rss_end_mb": samples[-1][1] if samples else rss_mb(pid),
    "healthz_polls": len(samples),
    "healthz_failed": sum(not s[2] for s in samples),
    "windows": windows(sent, samples, cfg.window_s, cfg.duration_s),
  }


def log_counts(lines: list[str]) -> dict:
  """The server's log lines: refusals by kind, and lines about /healthz (there must be none)."""
  refused = {k: 0 for k in BAD_KINDS}
  for line in lines:
    for k in BAD_KINDS:
      refused[k] += f"refused kind={k} " in line
  return {"refused": refused, "healthz_lines": sum("healthz" in line for line in lines)}


def failures(r: dict, cfg: SoakConfig) -> list[str]:
  """What did not hold, one line each; empty when the soak passed."""
  out = [f"{len(r['errors'])} errors, e.g. {r['errors'][0]}"] if r["errors"] else []
  if r["metrics"].get("refused", {}) != {k: n for k, n in r["refused"].items() if n}:
    out.append(f"/metrics refused {r['metrics'].get('refused')}, clients saw {r['refused']}")
  if r["metrics"].get("served") != r["requests"]:
    out.append(f"/metrics served {r['metrics'].get('served')}, clients got {r['requests']}")
  if r["log"]["refused"] != r["refused"]:
    out.append(f"log lines refused {r['log']['refused']}, clients saw {r['refused']}")
  if r["log"]["healthz_lines"]:
    out.append(f"{r['log']['healthz_lines']} log lines about /healthz")
  if r["healthz_failed"]:
    out.append(f"{r['healthz_failed']} of {r['healthz_polls']} /healthz polls failed")
  growth = r["rss_end_mb"] - r["rss_start_mb"]
  if growth > cfg.max_rss_growth_mb:
    out.append(f"RSS grew {growth:.0f} MiB (bound {cfg.max_rss_growth_mb:.0f})")
  return out


def table(r: dict) -> str:
  """The soak's figures as markdown: totals, then one row per window."""
  refused = ", ".join(f"{k} {n}" for k, n in r["refused"].items())
  lines = [
    f"{r['clients']} clients, {r['duration_s']:.0f} s, load {r['load_start']:.1f} -> "
    f"{r['load_end']:.1f}: {r['requests']} requests answered, refused {refused}, "
    f"{len(r['errors'])} errors; p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms; "
    f"server RSS {r['rss_start_mb']:.0f} -> {r['rss_end_mb']:.0f} MiB",
    "",
    "| window end (s) | answered | refused | errors | p50 (ms) | p99 (ms) | RSS (MiB) | load |",
    "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
  ]
  fmt = lambda x: "-" if x is None else f"{x:.1f}"
  for w in r["windows"]:
    lines.append(
      f"| {w['t_s']:.0f} | {w['requests']} | {w['refused']} | {w['errors']} | "
      f"{fmt(w['p50_ms'])} | {fmt(w['p99_ms'])} | {fmt(w['rss_mb'])} | {fmt(w['load'])} |"
    )
  return "\n".join(lines)
