"""The pod plan on paper: chips, hosts and input rate for pre-training the paper policy on DROID.

  python -m controlvla_jax.bench.pod --pipeline-json benchmarks/pipeline_now.json

FLOPs per sample are counted from the shapes (bench/flops.py: a pre-training step, every
parameter training, ViT-B/16 on two frames and the denoiser on the 396-token memory, x3 for
forward + backward). Per chip: samples/s = MFU x the chip's dense bf16 peak / FLOPs per sample,
at an assumed MFU (no accelerator figure was measured here; bench/device.py measures it). Per
host: the input rate its chips consume, against the input pipeline's samples/s per CPU core
(measured on this machine's cores at 224 px from 180x320 JPEG, training augmentation on) to
give the cores each host must spend on input. DROID: 76k successful episodes, 350 hours at 15 Hz
(the DROID paper), every step a window: about 18.9M windows per epoch.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys

from controlvla_jax.bench import flops
from controlvla_jax.models import config as mc

DROID_WINDOWS = 350 * 3600 * 15  # 350 h at 15 Hz
DAY_S = 86_400


@dataclasses.dataclass(frozen=True)
class Chip:
  name: str
  peak_tflops: float  # dense bf16, vendor figure
  chips_per_host: int
  host_cores: int  # physical cores of one host (vCPUs / 2)
  memory_gb: float


CHIPS = (
  Chip("TPU v5e", 197.0, 4, 56, 16),
  Chip("TPU v5p", 459.0, 4, 104, 95),
  Chip("H100 SXM (8-GPU node)", 989.4, 8, 104, 80),
)


def plan(mfu: float, pipeline_per_core: float, epochs_per_day: float = 1.0) -> dict:
  cfg = mc.paper()
  per_sample = flops.policy_train(cfg, 1)
  need = epochs_per_day * DROID_WINDOWS / DAY_S  # samples/s
  rows = []
  for chip in CHIPS:
    per_chip = mfu * chip.peak_tflops * 1e12 / per_sample
    per_host = per_chip * chip.chips_per_host
    chips = need / per_chip
    rows.append(
      {
        "chip": chip.name,
        "peak_tflops": chip.peak_tflops,
        "mfu": mfu,
        "samples_per_s_per_chip": per_chip,
        "chips_per_host": chip.chips_per_host,
        "input_per_host": per_host,
        "input_cores_per_host": per_host / pipeline_per_core,
        "host_cores": chip.host_cores,
        "chips_for_target": chips,
        "hosts_for_target": max(1, math.ceil(chips / chip.chips_per_host)),
        "epoch_hours_one_host": DROID_WINDOWS / per_host / 3600,
      }
    )
  return {
    "gflop_per_sample": per_sample / 1e9,
    "droid_windows": DROID_WINDOWS,
    "target_samples_per_s": need,
    "epochs_per_day": epochs_per_day,
    "pipeline_samples_per_s_per_core": pipeline_per_core,
    "rows": rows,
  }


def table(p: dict) -> str:
  lines = [
    f"FLOPs per sample (pre-training step, paper policy): {p['gflop_per_sample']:.0f} GFLOP; "
    f"a DROID epoch ({p['droid_windows'] / 1e6:.1f}M windows) a day needs "
    f"{p['target_samples_per_s']:.0f} samples/s; input pipeline "
    f"{p['pipeline_samples_per_s_per_core']:.0f} samples/s per core",
    "",
    "| chip | peak bf16 | samples/s per chip at MFU | chips per host | input per host | "
    "input cores per host | chips (hosts) for an epoch a day | epoch on one host |",
    "|---|---|---|---|---|---|---|---|",
  ]
  for r in p["rows"]:
    lines.append(
      f"| {r['chip']} | {r['peak_tflops']:.0f} TFLOP/s | {r['samples_per_s_per_chip']:.0f} "
      f"at {r['mfu']:.0%} | {r['chips_per_host']} | {r['input_per_host']:.0f} samples/s | "
      f"{r['input_cores_per_host']:.1f} of {r['host_cores']} | "
      f"{r['chips_for_target']:.2f} ({r['hosts_for_target']}) | "
      f"{r['epoch_hours_one_host']:.1f} h |"
    )
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--mfu", type=float, default=0.40, help="assumed MFU (the issue's target)")
  parser.add_argument(
    "--pipeline-samples-per-s",
    type=float,
    default=None,
    help="measured input-pipeline samples/s at 224 px",
  )
  parser.add_argument("--pipeline-cores", type=int, default=2, help="cores that measurement used")
  parser.add_argument("--pipeline-json", help="bench.pipeline.run output ({'paper': {...}})")
  parser.add_argument("--json", default="benchmarks/pod_plan.json")
  args = parser.parse_args(argv)
  rate = args.pipeline_samples_per_s
  if args.pipeline_json:
    rate = json.loads(pathlib.Path(args.pipeline_json).read_text())["paper"]["samples_per_s"]
  if rate is None:
    parser.error("give --pipeline-samples-per-s or --pipeline-json")
  p = plan(args.mfu, rate / args.pipeline_cores)
  p["table"] = table(p)
  pathlib.Path(args.json).write_text(json.dumps(p, indent=1) + "\n")
  print(p["table"])
  return 0


if __name__ == "__main__":
  sys.exit(main())
