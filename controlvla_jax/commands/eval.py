"""`controlvla eval --run DIR --task T`: closed-loop Meta-World rollouts through the server.

  controlvla eval --run runs/x --task bin-picking-v3 --trials 20
  controlvla eval --run runs/x --task bin-picking-v3 --delay-steps 4 --execution rtc
  controlvla eval --run runs/x --task bin-picking-v3 --layout 1000005 --video-dir out

--layout replays one trial of a study's trials.jsonl (its `layout_seed`; the sampler noise
follows from it), with the row's perturbation passed as --perturbation and the study's rollout
cap as --max-steps.

With --delay-steps or --execution the reply to each request arrives that many control steps late
and the simulation does not wait (sim/delayed.py); without them the environment waits for the
policy, as before.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from controlvla_jax.sim.delayed import EXECUTIONS
  from controlvla_jax.sim.perturb import PERTURBATIONS

  parser.add_argument("--run", required=True, help="training run directory to evaluate")
  parser.add_argument("--task", required=True, help="Meta-World task, e.g. pick-place-v3")
  parser.add_argument("--trials", type=int, default=50)
  parser.add_argument("--camera", default="gripperPOV", help="the camera the run was trained on")
  parser.add_argument("--seed", type=int, default=0, help="picks the held-out layouts")
  parser.add_argument("--max-steps", type=int, default=300)
  parser.add_argument("--video-dir", help="write rollout videos here")
  parser.add_argument("--videos", type=int, default=2, help="how many trials get a video")
  parser.add_argument("--out", help="append the result as a JSON line to this file")
  parser.add_argument(
    "--layout",
    type=int,
    default=None,
    help="replay the one trial on this layout seed (a trials.jsonl row's layout_seed); "
    "replaces --trials and --seed",
  )
  parser.add_argument(
    "--serve-jpeg-quality",
    type=int,
    default=None,
    help="JPEG round trip of every served frame at this quality, 0 for none "
    "(default: the run's data.serve_jpeg_quality)",
  )
  parser.add_argument(
    "--perturbation",
    choices=PERTURBATIONS,
    default=None,
    help="evaluate in a changed scene (sim/perturb.py; default: the training scene)",
  )
  parser.add_argument(
    "--delay-steps",
    type=int,
    default=None,
    help="control steps between a request and its reply (the simulation keeps stepping meanwhile)",
  )
  parser.add_argument(
    "--execution",
    choices=EXECUTIONS,
    default=None,
    help="sync: stop while the policy computes; async: request the next "
    "chunk while this one runs; rtc: async with the running chunk as the "
    "next one's prefix (default with --delay-steps: sync)",
  )
  parser.add_argument(
    "--prefix-mode",
    choices=["soft", "hard"],
    default="soft",
    help="with --execution rtc: guidance (soft) or inpainting (hard)",
  )


def run(args: argparse.Namespace) -> int:
  import json

  from controlvla_jax.errors import UserError
  from controlvla_jax.sim import delayed, evaluate

  common = dict(
    camera=args.camera,
    seed=args.seed,
    max_steps=args.max_steps,
    video_dir=args.video_dir,
    num_videos=args.videos,
    perturbation=args.perturbation,
  )
  if args.serve_jpeg_quality is not None:
    if not 0 <= args.serve_jpeg_quality <= 100:
      raise UserError(f"--serve-jpeg-quality must be 0-100, got {args.serve_jpeg_quality}")
    common["serve_jpeg_quality"] = args.serve_jpeg_quality
  record = {}
  delayed_run = args.delay_steps is not None or args.execution is not None
  if args.layout is not None:
    if delayed_run:
      raise UserError("--layout replays an undelayed trial; drop --delay-steps and --execution")
    if args.layout < 0:
      raise UserError(f"--layout must be a layout seed >= 0, got {args.layout}")
    args.trials = 1
    common.update(seed=0, layout_base=args.layout)  # trial 0 of base L is layout L
  if not delayed_run:
    res = evaluate.evaluate(args.run, args.task, args.trials, **common)
    if args.layout is not None:
      t = res.trials[0]
      print(
        f"layout {t.seed}, noise seed {t.noise_seed}: "
        f"{'success' if t.success else 'failure'} after {t.steps} steps"
      )
  else:
    if (args.delay_steps or 0) < 0:
      raise UserError(f"--delay-steps must be >= 0, got {args.delay_steps}")
    execution, delay = args.execution or "sync", args.delay_steps or 0
    res, stats = delayed.evaluate_delayed(
      args.run,
      args.task,
      args.trials,
      execution=execution,
      delay_steps=delay,
      prefix_mode=args.prefix_mode,
      **common,
    )
    record = {
      "execution": execution,
      "delay_steps": delay,
      "prefix_mode": args.prefix_mode,
      **delayed.stats_record(stats),
    }
    print(delayed.describe(stats))
  print(evaluate.summarize([res]))
  if args.out:
    with open(args.out, "a") as f:
      f.write(
        json.dumps(
          {
            "run": args.run,
            "task": res.task,
            "camera": res.camera,
            "successes": res.successes,
            "trials": len(res.trials),
            "seeds": [t.seed for t in res.trials],
            "success": [t.success for t in res.trials],
            "trial_steps": [t.steps for t in res.trials],
            "noise_seeds": [t.noise_seed for t in res.trials],
            "perturbation": args.perturbation,
            "serve_jpeg_quality": args.serve_jpeg_quality,
            **record,
          }
        )
        + "\n"
      )
  return 0
