"""Batch-1 chunk latency of the flow head (Euler) vs the diffusion head (DDIM), side by side.

Both heads run the same denoiser with the same parameters (the head changes no tensor), with the
object branch, at batch 1, in one process: every round times each arm `repeats` times after its
compiling call, the arms alternate round by round, and each figure is the median over rounds
(wall, and this process's CPU time, which moves less when a neighbour takes the cores). Rows:

  chunk               the sampler given the memory tokens (policy.sample_chunk): the memory's
                      and the time token's K/V once, then every step
  chunk, soft prefix  the same with a soft prefix of T_a / 2 actions (RTC's guidance: a VJP
                      through the denoiser at every step)
  policy              the whole sample_actions: the vision frames, object tokens, then the chunk
"""

from __future__ import annotations

import statistics

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from controlvla_jax import nnx_utils
from controlvla_jax.bench import timing
from controlvla_jax.models import denoiser as denoiser_lib, diffusion, policy as policy_lib

HEADS = ("flow", "diffusion")


def _prefix(cfg) -> diffusion.Prefix:
  half = cfg.action_horizon // 2
  weights = np.zeros((1, cfg.action_horizon), np.float32)
  weights[:, :half] = np.linspace(1.0, 0.2, half)
  return diffusion.Prefix(
    jnp.full((1, cfg.action_horizon, cfg.action_dim), 0.1), jnp.asarray(weights)
  )


def arms(base) -> dict[tuple[str, str], tuple]:
  """(row, head) -> (a jitted function, its arguments); both heads share one set of parameters."""
  out: dict[tuple[str, str], tuple] = {}
  model = policy_lib.create(base, jax.random.key(0))
  obs = jax.tree.map(jnp.asarray, base.fake_obs(1))
  memory, control = jax.jit(lambda o: model.encode_observation(o))(obs)
  noise = jax.random.normal(jax.random.key(1), (1, base.action_horizon, base.action_dim))
  state = nnx.state(model)
  for head in HEADS:
    cfg = base.replace(head=head)
    # nnx_utils.pure, not module_jit: the one state runs under each head's graphdef
    graphdef = nnx.graphdef(nnx_utils.abstract(policy_lib.factory(cfg)))
    chunk = jax.jit(
      nnx_utils.pure(
        graphdef, lambda policy, m, c, n, p: policy_lib.sample_chunk(policy.denoiser, m, c, n, p)
      )
    )
    out[("chunk", head)] = (chunk, (state, memory, control, noise, None))
    out[("chunk, soft prefix", head)] = (chunk, (state, memory, control, noise, _prefix(cfg)))
    whole = jax.jit(nnx_utils.pure(graphdef, policy_lib.ControlVLAPolicy.sample_actions))
    out[("policy", head)] = (whole, (state, obs, jax.random.key(2)))
  # interleaved, so the two heads of a figure are timed back to back in every round
  return {
    (row, head): out[(row, head)] for row in dict.fromkeys(r for r, _ in out) for head in HEADS
  }


def measure(base, rounds: int, repeats: int, log=print) -> tuple[list[dict], list[float]]:
  """-> (a row per (figure, head), the 1-minute load average after each round)."""
  runs = arms(base)
  samples = {k: {"ms": [], "cpu_ms": []} for k in runs}
  for key, (fn, args) in runs.items():
    log(f"compiling {key[0]} / {key[1]} ...")
    timing.block(fn(*args))
  loads = []
  for r in range(rounds):
    for key, (fn, args) in runs.items():
      t = timing.median_ms(lambda fn=fn, args=args: timing.block(fn(*args)), repeats, warmup=1)
      samples[key]["ms"].append(t["ms"])
      samples[key]["cpu_ms"].append(t["cpu_ms"])
    loads.append(timing.load_average())
    log(f"round {r + 1}/{rounds}: load {loads[-1]:.1f}")
  rows = []
  for (row, head), s in samples.items():
    steps = len(denoiser_lib.action_head(base.replace(head=head)).step_times)
    rows.append(
      {
        "row": row,
        "head": head,
        "steps": steps,
        "ms": statistics.median(s["ms"]),
        "min_ms": min(s["ms"]),
        "max_ms": max(s["ms"]),
        "cpu_ms": statistics.median(s["cpu_ms"]),
        "round_ms": s["ms"],
        "round_cpu_ms": s["cpu_ms"],
      }
    )
  return rows, loads


def table(rows: list[dict]) -> str:
  by = {(r["row"], r["head"]): r for r in rows}
  f0, d0 = by[(rows[0]["row"], "flow")], by[(rows[0]["row"], "diffusion")]
  lines = [
    f"| batch 1 | flow-{f0['steps']} | DDIM-{d0['steps']} | flow / DDIM |",
    "| --- | --- | --- | --- |",
  ]
  for row in dict.fromkeys(r["row"] for r in rows):
    f, d = by[(row, "flow")], by[(row, "diffusion")]
    cell = lambda x: (
      f"{x['ms']:.1f} ms (CPU {x['cpu_ms']:.0f} ms; {x['min_ms']:.1f}-{x['max_ms']:.1f})"
    )
    lines.append(f"| {row} | {cell(f)} | {cell(d)} | {f['ms'] / d['ms']:.2f} |")
  return "\n".join(lines)
