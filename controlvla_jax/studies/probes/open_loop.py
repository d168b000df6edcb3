"""A trained run's chunks on its own demos, open loop: how far its actions are from the demo's.

For every 4th step of each staged demo (a sweep's or a collection's `<name>.staging/`), the
run's serving policy (the path `controlvla serve` takes: the evaluation transform of the frames,
normalization, DDIM) gets the recorded observation (the T_o frames and poses up to that step)
and its chunk is compared with the training chunk of that step (windows.make_windows, the
action representation the run trained on). Printed: the position error in mm of the first 8
actions (what a rollout executes) per demo, per chunk position and per axis, the gripper's
error, and that of a chunk that does not move. A policy that cannot reproduce its own demos
open loop will not succeed closed loop; one that does may still fail on new layouts.

  python -m controlvla_jax.studies.probes.open_loop runs/sim_diagnosis/runs/conv_wide_s0 \
      runs/sim_diagnosis/data/bin_picking_gripperPOV_64.staging --demos 4
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

EXECUTED = 8  # actions of a chunk a rollout executes (sim/evaluate.COUNT)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("run", help="a training run's directory")
  parser.add_argument("staging", help="the demos' staging folder (<name>.staging)")
  parser.add_argument("--demos", type=int, default=4)
  parser.add_argument("--every", type=int, default=4, help="query every k-th step")
  parser.add_argument("--step", type=int, default=None, help="checkpoint (default: the newest)")
  args = parser.parse_args(argv)
  # Imported where the probe runs: TensorFlow loads before MuJoCo, and --help needs neither.
  from controlvla_jax.data import rlds

  rlds.import_tf()
  from controlvla_jax.data import actions, windows
  from controlvla_jax.serving import policy as policy_lib
  from controlvla_jax.sim import replay, staging
  from controlvla_jax.training import checkpoints

  run_cfg, _ = checkpoints.read_run_config(args.run)
  data = run_cfg.data
  policy, instruction = policy_lib.from_run(args.run, step=args.step)
  policy.warmup(instruction)
  t_o, t_a = run_cfg.model.obs_horizon, run_cfg.model.action_horizon
  paths = sorted(pathlib.Path(args.staging).rglob("*.npz"))[: args.demos]
  if not paths:
    raise SystemExit(f"no staged demos (*.npz) under {args.staging}")
  pos, grip, still, per_k, per_axis = [], [], [], [], []
  for path in paths:
    demo = staging.load(path)
    w = windows.make_windows(
      replay.demo_episode(demo),
      obs_horizon=t_o,
      action_horizon=t_a,
      action_space=data.action_space,
      action_target=data.action_target,
    )
    images = demo.observation[data.image_key]
    proprio = actions.proprio(
      demo.observation["cartesian_position"],
      demo.observation["gripper_position"],
      data.action_space,
    )
    mine = []
    for t in range(0, demo.length - 1, args.every):
      frames = [max(t - k, 0) for k in range(t_o - 1, -1, -1)]
      obs = {
        "image": images[frames],
        "proprio": proprio[frames].astype(np.float32),
        "instruction": instruction,
      }
      chunk, _ = policy.infer(policy.prepare(obs), seed=t)
      truth, pad = w["actions"][t], w["action_is_pad"][t]
      keep = ~pad[:EXECUTED]
      err = np.linalg.norm(chunk[:EXECUTED, :3] - truth[:EXECUTED, :3], axis=-1) * 1000
      mine.append(err[keep].mean())
      grip.append(np.abs(chunk[:EXECUTED, -1] - truth[:EXECUTED, -1])[keep].mean())
      still.append((np.linalg.norm(truth[:EXECUTED, :3], axis=-1) * 1000)[keep].mean())
      if keep.all():
        per_k.append(err)
        per_axis.append(np.abs(chunk[:EXECUTED, :3] - truth[:EXECUTED, :3]).mean(0) * 1000)
    pos += mine
    print(f"{path.stem}: position error {np.mean(mine):.1f} mm over {len(mine)} chunks", flush=True)
  print(
    f"all: position {np.mean(pos):.1f} mm (median {np.median(pos):.1f}); a chunk that does "
    f"not move: {np.mean(still):.1f} mm; gripper {np.mean(grip):.3f}"
  )
  print("by chunk position (mm):", " ".join(f"{e:.1f}" for e in np.mean(per_k, 0)))
  print("by axis x y z (mm):", " ".join(f"{e:.1f}" for e in np.mean(per_axis, 0)))


if __name__ == "__main__":
  main()
