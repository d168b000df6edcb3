"""Diagnostic probes whose outputs RESULTS.md cites: each a module with a `main(argv)`, run as
`python -m controlvla_jax.studies.probes.NAME` (its docstring has the command that wrote the
committed file).

  action_round_trip.py     a demo's actions replayed: how far the executed poses drift
  appearance_preview.py    a task under every appearance a study uses, as a figure
  chunk_probe.py           a policy's chunks against the expert's own trajectory
  denoiser_fit.py          whether each head's denoiser fits one fixed batch
  determinism.py           one cell trained in fresh processes: bitwise repeatability on a CPU
  first_frames.py          committed rollout videos against the first frame rendered here
  grasp_failures.py        failed rollouts sorted into grasp failure classes
  jpeg_skew.py             paired evaluations with and without the JPEG train/serve skew
  open_loop.py             a run's chunks on its own demos, open loop
  perturbation_preview.py  the appearance perturbations of one layout, as a figure
"""
