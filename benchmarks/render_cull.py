"""Per-render CPU ms with and without exact frustum culling (sim/culling.py), side by side.

  python benchmarks/render_cull.py [--task bin-picking-v3] [--seed 0] [--size 64] \
      [--json benchmarks/render_cull_cpu.json]

One process, one environment: along the scripted expert's episode on the layout of `seed`, each
state is rendered from each camera culled and not culled, in alternating order, and each render
(`Cameras.rgb` / `.segmentation`: update_scene, culling, draw, read-back) is timed in process CPU
time (Mesa's llvmpipe threads included) and wall time, and the culling step alone once more.
Every culled frame is compared with its unculled twin. Prints medians per camera and mode,
writes JSON with the load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

CASES = (
  ("gripperPOV", "rgb"),
  ("gripperPOV", "segmentation"),
  ("corner2", "rgb"),
  ("corner3", "rgb"),
)


def _timed(render, data, camera):
  cpu, wall = time.process_time(), time.perf_counter()
  frame = render(data, camera)
  return frame, 1e3 * (time.process_time() - cpu), 1e3 * (time.perf_counter() - wall)


def measure(task: str, seed: int, size: int) -> dict:
  from controlvla_jax.sim import env as env_lib

  env = env_lib.MetaWorldEnv(task, image_size=size, seed=seed, render=())
  cams = env.cameras
  samples = {case: {"on": [], "off": [], "dropped": [], "cull": []} for case in CASES}
  same = total = steps = 0
  env.reset(seed)
  done, success, left = False, False, 5  # to 5 steps past the first success, as expert.py
  while not done:
    for case in CASES:
      camera, mode = case
      render = getattr(cams, mode)
      frames = {}
      order = ("on", "off") if steps % 2 == 0 else ("off", "on")
      for arm in order:
        cams.cull = arm == "on"
        frames[arm], cpu, wall = _timed(render, env.data, camera)
        samples[case][arm].append((cpu, wall))
        if arm == "on":
          samples[case]["dropped"].append(cams.dropped)
      same += int((frames["on"] == frames["off"]).all())
      total += 1
      # The culling step alone: update_scene, then the culler (no draw).
      cams._renderer.update_scene(env.data, camera=camera, scene_option=cams.option)
      cpu = time.process_time()
      cams._culler(mode == "segmentation")
      samples[case]["cull"].append(1e3 * (time.process_time() - cpu))
    result = env.step(env.expert_action())
    steps += 1
    success = success or result.success
    left -= int(success)
    done = result.truncated or (success and left < 0)
  cams.cull = True
  rows = []
  for (camera, mode), s in samples.items():
    on_cpu = statistics.median(c for c, _ in s["on"])
    off_cpu = statistics.median(c for c, _ in s["off"])
    rows.append(
      {
        "camera": camera,
        "mode": mode,
        "renders_per_arm": len(s["on"]),
        "off_cpu_ms": off_cpu,
        "on_cpu_ms": on_cpu,
        "off_wall_ms": statistics.median(w for _, w in s["off"]),
        "on_wall_ms": statistics.median(w for _, w in s["on"]),
        "cpu_ratio": off_cpu / on_cpu,
        "cull_cpu_ms": statistics.median(s["cull"]),
        "geoms_dropped_median": statistics.median(s["dropped"]),
      }
    )
  return {
    "task": task,
    "seed": seed,
    "size": size,
    "steps": steps,
    "identical": [same, total],
    "rows": rows,
  }


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--task", default="bin-picking-v3")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--size", type=int, default=64)
  p.add_argument("--json", default=None)
  args = p.parse_args()
  from controlvla_jax.data import rlds

  rlds.import_tf()  # before MuJoCo renders (sim/camera.py)
  load = os.getloadavg()[0]
  out = measure(args.task, args.seed, args.size)
  out["load"] = [load, os.getloadavg()[0]]
  out["cpus"] = os.cpu_count()
  print(
    f"{out['task']} seed {out['seed']}, {out['size']} px, {out['steps']} steps; "
    f"identical frames {out['identical'][0]}/{out['identical'][1]}; "
    f"load {out['load'][0]:.1f} -> {out['load'][1]:.1f} on {out['cpus']} CPUs"
  )
  print(
    "| camera | mode | CPU ms, all geoms | CPU ms, culled | gain | of which culling "
    "| wall ms (all / culled) | geoms dropped |"
  )
  print("| --- | --- | --- | --- | --- | --- | --- | --- |")
  for r in out["rows"]:
    print(
      f"| {r['camera']} | {r['mode']} | {r['off_cpu_ms']:.1f} | {r['on_cpu_ms']:.1f} "
      f"| {r['cpu_ratio']:.2f}x | {r['cull_cpu_ms']:.2f} "
      f"| {r['off_wall_ms']:.1f} / {r['on_wall_ms']:.1f} "
      f"| {r['geoms_dropped_median']:.0f} |"
    )
  if args.json:
    with open(args.json, "w") as f:
      json.dump(out, f, indent=1)


if __name__ == "__main__":
  main()
