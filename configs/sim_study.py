"""The powered few-shot study in Meta-World (RESULTS.md section 3): does ControlVLA beat a
from-scratch baseline trained to its plateau, and do pre-training, the object branch and zero init
each help? Every number below was fixed before any ControlVLA result was seen.

Protocol:
- Corpus: 24 ML45 training tasks x 10 scripted demos (layouts 0-9), wrist camera (gripperPOV),
  64 px, ground-truth masks. Pre-training: the simulation policy (configs/sim.py: lr 1e-3,
  cosine, x_0 target, per-step action statistics) for 15,000 steps at batch 32. Prior check:
  the pre-trained policy on two of its own training tasks (pick-place, door-open), 10 held-out layouts each.
- Pilot (validation layouts only, seeds from 2,000,000): the from-scratch baseline exactly as a
  cell trains it (`dp_scratch`, 10 demos, lr 1e-3), one 4,000-step run per ML45 test task,
  evaluated at 1,000 / 2,000 / 3,000 / 4,000 steps on 20 layouts each. Rules, decided now:
  B is the smallest budget whose success, pooled over the five tasks, is within 10 points of
  the best budget's (`tables.pilot_decision`); the tasks are those whose baseline success at
  B lies in [15%, 70%], the main task the first of them in this order: bin-picking,
  hand-insert, box-close, door-lock, door-unlock; the second task the next one. (An intermediate checkpoint of a
  4,000-step cosine run has not annealed its learning rate, so the curve errs towards a
  larger B, in the baseline's favour.)
- Arms, all at budget B, the paper's recipe (`full`) unless labelled: on the main task
  ControlVLA, w/o object-centric, w/o zero init, w/o pre-training, Diffusion Policy from
  scratch, the gradient-masked `branch` preset, and scratch with 15,000 + B steps
  (compute-matched), and ControlVLA on a flow-matching head with and without the branch (the
  paper's ControlVLA@pi0; a second pre-training, the same corpus and steps); on the second
  task ControlVLA, w/o object-centric, w/o pre-training and the scratch baseline. Learning
  rate: 1e-3 from scratch (the diagnosis' best for the baseline, docs/sim_policy.md), 3e-4
  from the pre-trained weights (a third of the pre-training's, the released ratio: 3e-4
  pre-training, 1e-4 fine-tuning).
- 3 training seeds x 30 paired test layouts (seeds from 1,000,000: the same layouts for every
  arm of a seed), final EMA weights, at most 2.5x the task's longest expert demo per trial.
- Data scaling on the main task: ControlVLA vs scratch at 5, 10 and 20 demos.
- Generalization without retraining on the main task: the same test layouts with the task
  objects recoloured and with the table recoloured (sim/perturb.py), every arm.
- Analysis (studies/significance.py): per-seed counts, pooled rates with Wilson intervals, ControlVLA
  against each arm by a Cochran-Mantel-Haenszel test stratified by seed with Holm's
  correction, and a bootstrap over seeds and paired layouts for the difference.

Pilot outcome (docs/results/sim_study/trials.jsonl, stage "pilot"; validation, 20 layouts per
budget): success pooled over the five tasks 59, 70, 67 and 74 of 100 at 1k / 2k / 3k / 4k steps,
so B = 2,000 (70 is within 10 points of 74). At B: bin-picking 13/20, hand-insert 14/20,
box-close 7/20, door-lock 17/20, door-unlock 19/20; in [15%, 70%]: bin-picking, hand-insert,
box-close. Main task bin-picking, second hand-insert (box-close, also eligible, is not run).
A first pilot on the recipe before per-step action statistics had chosen the same
(docs/results/sim_study/pilot_pooled_stats.jsonl).

Compute estimate, from the new pilot's timings (three training or evaluation processes on the
2 cores, load about 5: 2.9 steps/s per process; 6.3 s per bin-picking trial, 3.2 s per
hand-insert trial): the two pre-trainings about 85 min each; per bin-picking cell about 12 min
of training and 10 min for its 90 trials (in-domain and the two perturbations); the
compute-matched arm about 100 min of training per seed; per hand-insert or scaling cell about
14 min. In all about 22 h of process time: about 11 h of wall time on two shards.

Changed during the main run, without changing any trial's rollout: from the perturbed
evaluations of w/o object-centric and w/o zero init (seed 0) on, evaluation renders only the
frames the policy is sent (1.7x faster per trial at load 5.5; tests/sim/test_evaluate.py checks
that the requests are identical) and seeds each trial's sampler noise from its layout, so a trial
replays exactly (`noise_seed` in trials.jsonl; the earlier rows have none: the server drew their
noise). From the main run's 12th cell on, the two shards take cells from one queue (the next
cell nobody holds, in cell order) instead of a fixed round-robin deal, which had given one shard
two of the three compute-matched cells; the cells and their trials are the same.

The compute-matched arm's own curve (a diagnostic added when seeds 0 and 1 of that arm had come
out level with ControlVLA, outside the protocol's tests): seed 2's run keeps its checkpoints at
4,000-16,000 steps (`matched_curve_steps`, train.keep_period), and each is evaluated on the
seed's 30 test layouts (stage "curve" in trials.jsonl).

The pre-trained policies are kept with the results (docs/results/sim_study/priors/<head>/, the
final EMA weights, about 4 MB each; studies/priors.py): a rerun fine-tunes from them instead of
pre-training again. They were kept from the main run's 21st cell on: the first pre-training runs
(the pilot's prior check and the first 20 cells) were lost with the machine they ran on, and the
same command pre-trained them again; each trial line names the fingerprint of its arm's prior
(`prior`, absent on the lines before). `--rerun TASK/DEMOS/ARM/SEED` trains a done cell again and
compares its trials one by one with the committed ones (studies/rerun.py).

Launch (resumes per cell; `--report` only regenerates RESULTS.md from
docs/results/sim_study/trials.jsonl; `--status --shard 0/2` prints where each cell stands,
which shard holds it, and an estimate of the time left on two shards):
  controlvla study --config sim_study --shard 0/2 &  controlvla study --config sim_study --shard 1/2
"""

from controlvla_jax.sim import tasks
from controlvla_jax.studies.study_config import StudyConfig

# ML45's training tasks without the wall variants (near-copies of their tasks) and disassemble,
# in ML45's order: the first 24.
PRETRAIN_TASKS = tuple(t for t in tasks.ML45_TRAIN if "-wall" not in t and t != "disassemble-v3")[
  :24
]
PILOT_TASKS = ("bin-picking-v3", "hand-insert-v3", "box-close-v3", "door-lock-v3", "door-unlock-v3")


def get_config() -> StudyConfig:
  return StudyConfig(
    out_dir="runs/sim_study",
    results_dir="docs/results/sim_study",
    results_md="RESULTS.md",
    pretrain_tasks=PRETRAIN_TASKS,
    pretrain_episodes=10,
    pretrain_steps=15_000,
    prior_tasks=("pick-place-v3", "door-open-v3"),
    prior_trials=10,
    pilot_tasks=PILOT_TASKS,
    pilot_steps=(1000, 2000, 3000, 4000),
    pilot_demos=10,
    pilot_seeds=(0,),
    pilot_trials=20,
    # Written from the pilot under the rules above (see the docstring), before any ControlVLA
    # number: B and the two tasks, the main one first.
    eval_tasks=("bin-picking-v3", "hand-insert-v3"),
    finetune_steps=2000,
    demos=(10,),
    variants=(
      "controlvla",
      "no_object_branch",
      "no_zero_init",
      "branch_no_pretrain",
      "dp_scratch",
      "branch_only",
      "dp_scratch_matched",
      # The paper's ControlVLA@pi0 (issue: the flow head): the branch on a flow-matching head,
      # and that head alone, from their own flow pre-training; they run after every other cell.
      "controlvla_flow",
      "flow_no_object_branch",
    ),
    secondary_variants=("controlvla", "no_object_branch", "branch_no_pretrain", "dp_scratch"),
    seeds=(0, 1, 2),
    trials=30,
    perturbations=("object_color", "table_color"),
    scaling_task="bin-picking-v3",
    scaling_demos=(5, 10, 20),
    scaling_variants=("controlvla", "dp_scratch"),
    scratch_lr=1e-3,
    finetune_lr=3e-4,
    camera="gripperPOV",
    image_size=64,
    batch_size=32,
    eval_max_steps=0,  # 2.5 x the task's longest demo
    collect_max_steps=500,
    num_videos=1,
    # Added after the compute-matched seeds 0 and 1 had finished, with their results seen (a
    # diagnostic, outside the protocol's tests): seed 2's run keeps these checkpoints, and each
    # is evaluated on the seed's 30 test layouts. Its 2,000-step checkpoint was gone by then.
    matched_curve_steps=(4000, 6000, 8000, 10000, 12000, 14000, 16000),
    matched_curve_seeds=(2,),
    # Kept with the results from the main run's 21st cell on (the first pre-training runs were
    # lost with the machine they ran on): every later cell, on any machine, starts from these.
    publish_priors=True,
  )
