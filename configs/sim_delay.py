"""The delay study's policies (RESULTS.md section 4): the simulation policy of section 1, trained
as section 1 trains it (bin-picking-v3, wrist camera, 64 px, 10 demos, 2,500 steps at batch 32,
lr 1e-3, per-step action statistics, configs/sim_scratch.py's `sim_perstep`), once as it is and
once with training-time real-time chunking (`train.rtc_max_delay=8`: a prefix of 0..8 clean
actions drawn uniformly per example, kept out of the loss). Training seed 0 for both, the same
demos and data order; each is also scored on 20 held-out test layouts, as section 1 scores its
seeds.

  controlvla sweep --config sim_delay
  python -m controlvla_jax.studies.delay_study --run runs/sim_delay/runs/sim_perstep_s0 \\
      --rtc-train-run runs/sim_delay/runs/sim_perstep_rtc8_s0 --task bin-picking-v3 \\
      --modes sync,async,rtc,rtc_hard,rtc_train --delays 0,2,4,6,8,real --rate-hz 10 \\
      --trials 30 --max-steps 350 --out docs/results/delay_study_sim.jsonl \\
      --plot docs/results/delay_study_sim.png
"""

import dataclasses

from controlvla_jax import config as config_lib
from controlvla_jax.studies.sweep import Arm, chain, edit

RTC_MAX_DELAY = 8  # the largest delay of the study's grid, in control steps


def get_config():
  section1 = config_lib.load("sim_scratch")
  per_step = next(a for a in section1.arms if a.name == "sim_perstep")
  rtc = Arm(
    f"sim_perstep_rtc{RTC_MAX_DELAY}",
    f"sim_perstep trained with training-time RTC: a clean prefix of 0..{RTC_MAX_DELAY} actions "
    "per example (uniform), out of the loss",
    chain(per_step.change, edit("train", rtc_max_delay=RTC_MAX_DELAY)),
  )
  return dataclasses.replace(section1, out_dir="runs/sim_delay", arms=(per_step, rtc), seeds=(0,))
