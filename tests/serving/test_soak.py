"""The server soak's short version (bench/soak.py): a real `controlvla serve` subprocess, a few
concurrent clients for a few seconds with bad requests mixed in."""

import jax

from controlvla_jax.bench import soak


def test_server_soak(monkeypatch):
  """3 clients for 6 s, every 8th request bad: no errors; every refusal counted by kind at
  /metrics and in one log line each, equal to what the clients sent; no line for the /healthz
  polls; the server's memory grows by at most 64 MiB; latency figures in every window."""
  monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(jax.config.jax_compilation_cache_dir))
  monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
  cfg = soak.SoakConfig(clients=3, duration_s=6, window_s=2, bad_fraction=1 / 8, poll_s=0.5)
  r = soak.run(cfg, log=lambda msg: None)
  assert r["failures"] == [], r["failures"]
  assert all(n >= 1 for n in r["refused"].values()), r["refused"]
  assert r["metrics"]["refused"] == r["log"]["refused"] == r["refused"]
  assert r["requests"] > 3 * cfg.clients and r["healthz_polls"] >= 4
  assert [w["t_s"] for w in r["windows"]] == [2, 4, 6]
  assert all(w["requests"] and w["p99_ms"] >= w["p50_ms"] > 0 for w in r["windows"])
  assert r["rss_start_mb"] > 50 and r["rss_end_mb"] - r["rss_start_mb"] <= 64
  assert "RSS" in soak.table(r) and len(soak.table(r).splitlines()) == 4 + len(r["windows"])


def test_a_soak_failure_is_named():
  """The checks fail on what they check: a refusal the server did not count, a /healthz log
  line, memory that grew past its bound."""
  sent = {"Unauthorized": 1, "MessageTooLarge": 2, "InvalidObservation": 0}
  r = {
    "errors": [],
    "refused": sent,
    "requests": 10,
    "metrics": {"served": 10, "refused": {"Unauthorized": 1, "MessageTooLarge": 2}},
    "log": {"refused": sent, "healthz_lines": 0},
    "healthz_polls": 4,
    "healthz_failed": 0,
    "rss_start_mb": 400.0,
    "rss_end_mb": 420.0,
  }
  cfg = soak.SoakConfig(max_rss_growth_mb=32)
  assert soak.failures(r, cfg) == []
  bad = {
    **r,
    "metrics": {"served": 9, "refused": {"Unauthorized": 1}},
    "log": {"refused": sent, "healthz_lines": 2},
    "rss_end_mb": 500.0,
  }
  got = soak.failures(bad, cfg)
  assert len(got) == 4 and "/metrics refused" in got[0] and "/metrics served 9" in got[1]
  assert "2 log lines about /healthz" in got[2] and "RSS grew 100 MiB (bound 32)" in got[3]
