"""Why a trained run's pick-and-place rollouts fail: each trial traced and put in one class.

Runs `--trials` closed-loop rollouts of the run's policy exactly as `controlvla eval` does (its
server on 127.0.0.1, the NumPy broker executing actions 0..7 of every chunk, the same layouts:
`--layouts test` is evaluate's held-out seeds, `validation` the sweeps'), and records every step's
hand and object position (Meta-World's own state: the object is obs[4:7]), the gripper command
and the measured finger closure. Each trial is then one of:

  success              the env's success flag
  never closed         the gripper command never rose above 0.05 (what closes the fingers)
  missed               the fingers closed fully (closure > 0.95) and never held the object
  held, not lifted     the fingers held the object (closure in [0.3, 0.95] for 20 steps or
                       more) but it never rose 3 cm
  lifted, not placed   the object rose 3 cm or more and the task still failed

Also printed per trial: where the object stood, and how far (xy) it stood from the nearest of
the demos' layouts (seeds 0..demos-1), since a policy from 10 demos may fail where they do not
reach. Writes one JSON line per trial with `--out`; `--views PNG` also saves the policy's own
frames (the camera it reads, 3x enlarged) at steps 0, 8, ..., 40 of the first `--view-trials`
trials, one row per trial labelled with its class.

  python -m controlvla_jax.studies.probes.grasp_failures \
      runs/sim_scratch_bin_picking/runs/sim_pooled_s0 \
      --task bin-picking-v3 --trials 20 --out docs/results/grasp_failures.jsonl
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib

import numpy as np

CLOSE_COMMAND = 0.05  # a gripper command above this closes the fingers (sim/pose.gripper_command)
HELD = (0.3, 0.95)  # finger closure while holding an object (fully closed on nothing: 1.0)
HELD_STEPS = 20
LIFT = 0.03  # metres the object must rise to count as lifted


def classify(success: bool, trace: list[dict]) -> str:
  if success:
    return "success"
  if not any(s["grip_cmd"] > CLOSE_COMMAND for s in trace):
    return "never closed"
  rise = max(s["obj"][2] for s in trace) - trace[0]["obj"][2]
  if rise >= LIFT:
    return "lifted, not placed"
  if sum(HELD[0] <= s["closure"] <= HELD[1] for s in trace) >= HELD_STEPS:
    return "held, not lifted"
  return "missed"


def _xy_mm(step: dict) -> float:
  return round(1000 * float(np.linalg.norm(np.subtract(step["hand"][:2], step["obj"][:2]))), 1)


def _save_views(path: str, rows: list) -> None:
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  import cv2

  strips = []
  for frames, label in rows:
    big = [cv2.resize(f, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST) for f in frames]
    strip = np.concatenate(big + [np.zeros_like(big[0])] * (6 - len(big)), 1)
    cv2.putText(strip, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    strips.append(strip)
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  cv2.imwrite(path, cv2.cvtColor(np.concatenate(strips, 0), cv2.COLOR_RGB2BGR))
  print("wrote", path)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("run", help="a training run's directory")
  parser.add_argument("--task", default="bin-picking-v3")
  parser.add_argument("--trials", type=int, default=20)
  parser.add_argument(
    "--trial-list", default=None, help="only these trial indices (their layouts unchanged)"
  )
  parser.add_argument("--layouts", choices=("test", "validation"), default="test")
  parser.add_argument("--seed", type=int, default=0, help="the evaluation seed (layouts)")
  parser.add_argument("--demos", type=int, default=10, help="the run's demos: seeds 0..demos-1")
  parser.add_argument("--max-steps", type=int, default=350)
  parser.add_argument("--out", default=None, help="JSON lines, one per trial")
  parser.add_argument("--views", default=None, help="a PNG of the policy's frames per trial")
  parser.add_argument("--view-trials", default="0,1,2,3", help="trials in --views, in order")
  args = parser.parse_args(argv)

  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_client import ActionChunkBroker, PolicyClient
  from controlvla_jax.sim import evaluate
  from controlvla_jax.sim.env import MetaWorldEnv
  from controlvla_jax.studies import sweep
  from controlvla_jax.training import checkpoints

  run_cfg, _ = checkpoints.read_run_config(args.run)
  image_key, space = run_cfg.data.image_key, run_cfg.data.action_space
  base = sweep.VALIDATION_LAYOUTS if args.layouts == "validation" else evaluate.EVAL_SEED_OFFSET
  size = run_cfg.model.vision.image_size
  rows, counts, views = [], collections.Counter(), {}
  view_trials = [int(t) for t in args.view_trials.split(",")] if args.views else []
  with (
    evaluate.ServedRun(args.run) as url,
    MetaWorldEnv(args.task, image_size=size, max_steps=args.max_steps, render=(image_key,)) as env,
  ):
    demo_xy = []
    for s in range(args.demos):
      env.reset(s)
      demo_xy.append(env.state[4:6].copy())
    demo_xy = np.stack(demo_xy)
    client = PolicyClient(url, timeout=120.0)
    broker = ActionChunkBroker(client, offset=evaluate.OFFSET, count=evaluate.COUNT)
    indices = (
      [int(t) for t in args.trial_list.split(",")] if args.trial_list else range(args.trials)
    )
    for i in indices:
      layout = evaluate.layout_seed(args.seed, i, base)
      trace, frames = [], []

      def record(obs, action, i=i, trace=trace, frames=frames):
        if i in view_trials and len(trace) <= 40 and len(trace) % 8 == 0:
          frames.append(obs[image_key])
        trace.append(
          {
            "hand": env.state[:3].round(4).tolist(),  # Meta-World's state: hand, then object
            "obj": env.state[4:7].round(4).tolist(),
            "grip_cmd": float(action[-1]),
            "closure": float(obs["gripper_position"][0]),
          }
        )

      success = evaluate.run_trial(
        env, broker, layout, image_key, space, False, on_step=record
      ).success
      start = np.asarray(trace[0]["obj"])
      kind = classify(success, trace)
      counts[kind] += 1
      if frames:
        views[i] = (frames, f"trial {i}: {kind}, object x {start[0]:+.3f}")
      nearest = float(np.min(np.linalg.norm(demo_xy - start[:2], axis=1)))
      closes = [t for t, s in enumerate(trace) if s["grip_cmd"] > CLOSE_COMMAND]
      row = {
        "trial": i,
        "layout_seed": layout,
        "success": success,
        "class": kind,
        "steps": len(trace),
        "object_xy": start[:2].round(4).tolist(),
        "nearest_demo_mm": round(nearest * 1000, 1),
        "first_close_step": closes[0] if closes else None,
        "hand_to_object_xy_mm_at_close": _xy_mm(trace[closes[0]]) if closes else None,
      }
      rows.append(row)
      print(
        f"trial {i:2d} {kind:19s} object x {start[0]:+.3f} y {start[1]:.3f}, "
        f"{row['nearest_demo_mm']:5.1f} mm from the nearest demo layout",
        flush=True,
      )
  print(dict(counts))
  print("demo layouts (x, y):", " ".join(f"({x:+.3f}, {y:.3f})" for x, y in demo_xy))
  if args.views:
    _save_views(args.views, [views[t] for t in view_trials if t in views])
  if args.out:
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
      for row in rows:
        f.write(
          json.dumps({"run": args.run, "task": args.task, "layouts": args.layouts, **row}) + "\n"
        )


if __name__ == "__main__":
  main()
