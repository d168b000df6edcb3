"""The accelerator table names the model that ran, in every row, skipped and failed ones too."""

from controlvla_jax.bench import device

FIXTURE = {
  "size": "tiny",
  "figures": [
    {
      "kind": "device",
      "arg": None,
      "device_kind": "cpu",
      "devices": 1,
      "peak_key": None,
      "peak_bf16_tflops": None,
      "jax": "0",
      "matmul_n": 1024,
      "matmul_bf16_tflops": 0.1,
    },
    {
      "kind": "train",
      "arg": 0,
      "name": "paper policy, full, bf16, attention auto",
      "size": "tiny",
      "batch": 4,
      "step_ms": 42.7,
      "samples_per_s": 94.0,
      "mfu": None,
      "peak_bytes_in_use": None,
      "compiled_peak_bytes": 1e7,
    },
    {"kind": "train", "arg": 2, "name": "paper policy, full, f32", "error": "timed out after 34 s"},
    {
      "kind": "train",
      "arg": 3,
      "name": "paper policy, full, bf16, remat full",
      "skipped": "the 300 s budget was spent",
    },
  ],
}


def test_every_row_names_the_model_that_ran():
  rows = device.table(FIXTURE).splitlines()[4:]
  assert rows[0].startswith("| train tiny policy, full, bf16, attention auto (batch 4) | 42.7 ms")
  assert rows[1] == "| train tiny policy, full, f32 | failed: timed out after 34 s | | | |"
  assert (
    rows[2] == "| train tiny policy, full, bf16, remat full | the 300 s budget was spent | | | |"
  )
  assert not any("paper" in r for r in rows)
