"""The simulation policy from scratch on held-out layouts: 3 training seeds x 20 test trials on one
task (bin-picking by default), wrist camera, 64 px, 10 demos, 2,500 steps at batch 32 (under
10 minutes of training on 2 CPU cores): `mc.sim()` (x_0 prediction) at lr 1e-3 without
augmentation, action statistics per chunk position, the demos held in memory (configs/sim.py;
the diagnosis that chose it: docs/sim_policy.md). RESULTS.md reports it; `sim_pooled` and
`sim_keypoints32` are the earlier recipe and a variant of it, kept so their rows rerun.

Launch (resumes per cell):
  controlvla sweep --config sim_scratch --arms sim_perstep
  controlvla sweep --config sim_scratch --arms sim_perstep --set task=hand-insert-v3 \
      out_dir=runs/sim_scratch_hand_insert 'seeds=[0]' max_steps=400
  controlvla sweep --config sim_scratch --arms sim_perstep --set task=pick-place-v3 \
      out_dir=runs/sim_scratch_pick_place 'seeds=[0]'
"""

from controlvla_jax.studies.sweep import Arm, SweepConfig, chain, edit

_pooled = edit("data", action_stats="pooled")  # the released single min-max range over the chunk
_keypoints = chain(edit("model.vision", keypoints=32), _pooled)
_per_step = edit("data", action_stats="per_step")
_per_step_vpred = chain(_per_step, edit("model.diffusion", prediction="v_prediction"))


def get_config() -> SweepConfig:
  return SweepConfig(
    out_dir="runs/sim_scratch_bin_picking",
    base="sim",
    task="bin-picking-v3",
    arms=(
      Arm(
        "sim_perstep",
        "the simulation policy (mc.sim: x_0, lr 1e-3, no augmentation, action statistics per "
        "chunk position), from scratch (sim_diagnosis: lr1e-3_2500_perstep)",
        _per_step,
      ),
      Arm(
        "sim_pooled",
        "the simulation policy with the released single action range over the chunk (its "
        "recipe before per-step statistics)",
        _pooled,
      ),
      Arm(
        "sim_keypoints32",
        "sim_pooled with a token of 32 spatial-softmax keypoints per frame "
        "(sim_diagnosis: lr1e-3_2500_keypoints32)",
        _keypoints,
      ),
      Arm(
        "sim_perstep_vpred",
        "sim_perstep predicting the velocity (sim_diagnosis: lr1e-3_2500_perstep_vpred)",
        _per_step_vpred,
      ),
    ),
    demos=10,
    seeds=(0, 1, 2),
    trials=20,
    steps=2500,
    batch_size=32,
    max_steps=350,
    layouts="test",
  )
