"""The simulation policy from scratch on held-out layouts: 3 training seeds x 20 test trials on one
task (bin-picking by default), wrist camera, 64 px, 10 demos, 3,000 steps at batch 32 (the
budget of the diagnosis, docs/sim_policy.md): `mc.sim()` (x_0 prediction) without augmentation,
the demos held in memory. RESULTS.md reports it.

Launch (resumes per cell):
  controlvla sweep --config sim_scratch
  controlvla sweep --config sim_scratch --set task=hand-insert-v3 out_dir=runs/sim_scratch_hand_insert
  controlvla sweep --config sim_scratch --set task=pick-place-v3 out_dir=runs/sim_scratch_pick_place
"""

from controlvla_jax.sim.sweep import Arm, SweepConfig


def get_config() -> SweepConfig:
  return SweepConfig(
    out_dir="runs/sim_scratch_bin_picking",
    base="sim",
    task="bin-picking-v3",
    arms=(
      Arm("sim", "the simulation policy (mc.sim: x_0 prediction, no augmentation), from scratch"),
    ),
    demos=10,
    seeds=(0, 1, 2),
    trials=20,
    steps=3000,
    batch_size=32,
    max_steps=350,
    layouts="test",
  )
