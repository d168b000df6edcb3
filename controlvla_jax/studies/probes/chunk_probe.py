"""A run's chunks on the expert's own trajectory: where the policy would send the hand, where the
expert does, at the same states.

The scripted expert drives each layout; every `--every` steps the run's serving policy (its
server on 127.0.0.1, the NumPy broker, the frames and poses `controlvla eval` sends) is queried
with the history so far, and its chunk (absolute targets) is compared with the targets the
expert commanded over the same steps. The expert's states are the demos' own for layouts
0..demos-1, so an error there is a fit error, not a distribution shift. Printed per layout and
query: the x/y of the policy's action `--position` of the chunk and the expert's target at that
step, both relative to the object's start, in mm; `--out` writes one JSON line per query.

  python -m controlvla_jax.studies.probes.chunk_probe \
      runs/sim_scratch_bin_picking/runs/sim_pooled_s0 \
      --task bin-picking-v3 --layouts test --trials 0,2,3,16 --demo-layouts 1,4,9
"""

from __future__ import annotations

import argparse
import json

import numpy as np


class _Recording:
  """A PolicyClient that keeps the last reply's absolute targets."""

  def __init__(self, client):
    self._client, self.last = client, None
    self.metadata = client.metadata

  def infer(self, obs, **kw):
    reply = self._client.infer(obs, **kw)
    self.last = np.asarray(reply["targets"] if "targets" in reply else reply["actions"])
    return reply


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("run")
  parser.add_argument("--task", default="bin-picking-v3")
  parser.add_argument("--layouts", choices=["test", "validation"], default="test")
  parser.add_argument("--seed", type=int, default=0, help="the evaluation seed (its layouts)")
  parser.add_argument("--trials", default="", help="held-out trial indices, comma-separated")
  parser.add_argument("--demo-layouts", default="", help="demo layout seeds, comma-separated")
  parser.add_argument("--every", type=int, default=8, help="query every k-th step")
  parser.add_argument("--queries", type=int, default=3)
  parser.add_argument("--position", type=int, default=7, help="the chunk action compared")
  parser.add_argument("--out", default=None)
  args = parser.parse_args(argv)
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_client import ActionChunkBroker, PolicyClient
  from controlvla_jax.sim import evaluate
  from controlvla_jax.sim.env import MetaWorldEnv
  from controlvla_jax.studies import sweep
  from controlvla_jax.training import checkpoints

  run_cfg, _ = checkpoints.read_run_config(args.run)
  key, space = run_cfg.data.image_key, run_cfg.data.action_space
  base = sweep.VALIDATION_LAYOUTS if args.layouts == "validation" else evaluate.EVAL_SEED_OFFSET
  layouts = [
    ("trial", int(i), evaluate.layout_seed(args.seed, int(i), base))
    for i in filter(None, args.trials.split(","))
  ]
  layouts += [("demo", int(s), int(s)) for s in filter(None, args.demo_layouts.split(","))]
  horizon = args.every * (args.queries - 1) + args.position + 1
  rows = []
  with (
    evaluate.ServedRun(args.run) as url,
    MetaWorldEnv(
      args.task, image_size=run_cfg.model.vision.image_size, max_steps=horizon + 1, render=(key,)
    ) as env,
  ):
    client = _Recording(PolicyClient(url, timeout=120.0))
    broker = ActionChunkBroker(client, offset=0, count=args.every)
    for kind, index, seed in layouts:
      obs = env.reset(seed)
      broker.reset()
      start = env.state[4:6].copy()  # Meta-World's state: the object's x, y
      commanded, chunks = [], {}
      for t in range(horizon):
        broker.act(evaluate.frame_for_policy(obs, key, space, env.instruction, False))
        if t % args.every == 0 and len(chunks) < args.queries:
          chunks[t] = evaluate.to_target(client.last[args.position], space)[:2]
        delta = env.expert_action()
        commanded.append(env.target_from_delta(delta)[:2])
        obs = env.step(delta).obs
      parts = []
      for t, target in chunks.items():
        policy = (target - start) * 1000
        expert = (commanded[t + args.position] - start) * 1000
        rows.append(
          {
            "run": args.run,
            "layout": kind,
            "index": index,
            "layout_seed": seed,
            "object_x": round(float(start[0]), 4),
            "query_step": t,
            "position": args.position,
            "policy_mm": policy.round(1).tolist(),
            "expert_mm": expert.round(1).tolist(),
            "error_mm": round(float(np.linalg.norm(policy - expert)), 1),
          }
        )
        parts.append(
          f"q{t}: policy {policy[0]:+4.0f} {policy[1]:+4.0f} | expert {expert[0]:+4.0f} "
          f"{expert[1]:+4.0f}"
        )
      print(f"{kind} {index:3d} (object x {start[0]:+.3f}): " + " ; ".join(parts), flush=True)
  if args.out:
    with open(args.out, "a") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)


if __name__ == "__main__":
  main()
