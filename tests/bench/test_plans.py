"""The accelerator table's bookkeeping: the chip's peak by name, the memory count from the program
(remat and accumulation shrink what the backward keeps), and the pod plan's arithmetic."""

import pytest

from controlvla_jax.bench import device, memory_table as mt, pod
from controlvla_jax.models import config as mc


@pytest.mark.parametrize(
  "kind, peak",
  [
    ("NVIDIA H100 80GB HBM3", 989.4),
    ("NVIDIA H100 PCIe", 756.0),
    ("NVIDIA H200", 989.4),
    ("NVIDIA A100-SXM4-80GB", 312.0),
    ("TPU v5 lite", 197.0),
    ("TPU v5", 459.0),
    ("cpu", None),
  ],
)
def test_peak_by_device_kind(kind, peak):
  assert device.peak_tflops(kind)[1] == peak


def test_memory_estimate_parts_and_levers():
  small = mc.tiny()
  base = mt.estimate(mt.Variant("full", "float32"), 16, small)
  parts = ("state_bytes", "batch_bytes", "gradient_bytes", "residual_bytes", "workspace_bytes")
  assert base["estimate_bytes"] == sum(base[k] for k in parts)
  assert base["gradient_bytes"] == base["trainable_bytes"]
  remat = mt.estimate(mt.Variant("full", "float32", remat="full"), 16, small)
  assert remat["residual_bytes"] < 0.8 * base["residual_bytes"]
  assert remat["workspace_bytes"] == base["workspace_bytes"] > 0  # one layer, at the same batch
  accum = mt.estimate(mt.Variant("full", "float32", accum=4), 16, small)
  assert accum["residual_bytes"] < 0.5 * base["residual_bytes"]
  assert accum["gradient_bytes"] == 2 * base["trainable_bytes"]  # the accumulator
  branch = mt.estimate(mt.Variant("branch", "float32"), 16, small)
  assert branch["optimizer_bytes"] < 0.2 * base["optimizer_bytes"]
  assert branch["residual_bytes"] < base["residual_bytes"]  # the frozen ViT keeps nothing
  assert mt.fits(15e9) == "24 GB" and mt.fits(90e9) == "> 80 GB"


def test_pod_plan_arithmetic():
  p = pod.plan(mfu=0.4, pipeline_per_core=400.0)
  h100 = next(r for r in p["rows"] if r["chip"].startswith("H100"))
  assert h100["samples_per_s_per_chip"] == pytest.approx(
    0.4 * 989.4e12 / (p["gflop_per_sample"] * 1e9)
  )
  assert h100["input_cores_per_host"] == pytest.approx(8 * h100["samples_per_s_per_chip"] / 400.0)
  assert p["target_samples_per_s"] == pytest.approx(350 * 3600 * 15 / 86400)
  assert h100["hosts_for_target"] >= 1
