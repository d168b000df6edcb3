"""The decisive few-shot study in Meta-World (issue 35): does pre-training help few-shot
adaptation once the prior is worth having, does the object branch raise the ceiling or only the
speed, and does an object-centric policy from a diverse prior hold under appearance change?
Every rule below was written before any of its test numbers was seen; the study decides the rest
(which priors, settings, learning rates, normalizers and steps) from validation layouts alone,
by these rules, in code (studies/decisive/selection.py, decisions.py).

Protocol:
- Priors (dose-response), every corpus episode with its own randomized appearance (object hues,
  table texture, lights: `controlvla collect --appearance random`, sim/appearance.py `draw`,
  recorded per episode in the corpus manifest), corner2 recorded as the corpus' exterior camera:
  P240 = the old study's 24 ML45 training tasks x 10 demos, P900 = all 45 ML45 training tasks
  x 20, P2250 = 45 x 50, pre-trained with seeds 0 and 1 (p2250s0, p2250s1), and p2250s0 once
  more on the corner2 frames (p2250s0c2, the second camera's prior). The smaller corpora and
  the check tasks' sets are the largest corpus' episodes (the same layout seeds and draws,
  linked from its staging, studies/decisive/corpora.py). The graded test conditions are never
  drawn: a draw keeps every object hue at least 15 degrees from 30, 90, 180 (and 330, 270) and
  takes its table from the training families only (stripes, checker, tinted wood); every corpus
  manifest is checked against the conditions after collection (`appearance.conflicts`), and a
  conflict stops the study. Pre-training: the simulation policy (configs/sim.py, cosine, final
  EMA weights), steps = 15,000 x sqrt(episodes / 240) to the nearest 1,000 (P240 15,000, P900
  29,000, P2250 46,000): linear scaling would give P2250 140,625 steps, about 13 h per run on
  the 2-core CPU at the old study's 2.9 steps/s; the square root gives it 46,000 (about 4.4 h),
  and the prior check below says whether that made a prior worth testing.
- Prior check, per prior: its own policy (no fine-tuning) on 4 of its training tasks
  (pick-place, door-open, coffee-push, peg-insert-side), 20 validation layouts each, against a
  single-task Diffusion Policy from scratch trained on that task's episodes of the same corpus
  (10, 20 or 50; lr 1e-3, the diagnosis' lr for scratch, docs/sim_policy.md) and tested at the
  step its validation curve selects (below), on the same layouts, which favours scratch. The
  prior wins a task when its success is higher; a prior that wins fewer than 3 of the 4 is not
  used, and the report says so. Pre-trained arms start from the largest usable prior of their
  camera (p2250s0, then p2250s1, P900, P240).
- Settings with headroom, in this order: (bin-picking, 5 demos), (hand-insert, 10), (box-close,
  10); spares in this order: (door-lock, 5), (door-unlock, 5), (box-close, 5), (hand-insert, 5).
  A setting whose from-scratch Diffusion Policy, at its chosen lr and selected step on seed 0's
  validation layouts, reaches 70% has no headroom: it is reported as such and the next spare
  takes its place, until 3 settings have headroom. The main setting is the first of them.
  Few-shot demos: canonical appearance, layout seeds 0 .. demos-1.
- Arms: ControlVLA (`controlvla`), w/o object-centric (`no_object_branch`), w/o pre-training
  (`branch_no_pretrain`), Diffusion Policy from scratch (`dp_scratch`), all `full` fine-tuning;
  the pre-trained arms from the largest usable prior on every setting. Dose response on the main
  setting: ControlVLA and w/o object-centric from every usable prior (the scratch arms are the
  0-episode point).
- Confounds out: every arm's peak lr (every parameter) is chosen from {3e-4, 1e-3}, and a
  pre-trained arm's action normalizer `norm` from {"prior" (the prior's statistics as
  released), "task" (refit on the few-shot set)}, by one rule on seed 0's validation layouts:
  the grid point whose run has the highest validation success at its selected step, then the
  highest best success, then the first in grid order (lr 3e-4 before 1e-3, "prior" before
  "task"). The from-scratch arms always fit their own ("task"). The main stage runs seeds 0, 1,
  2 at the chosen point; its seed 0 is the selection's run.
- Each arm at its plateau: AdamW at a constant lr after a 500-step linear warm-up, EMA (power
  0.75), 8,000 steps, a checkpoint kept every 1,000; each checkpoint's EMA policy on 20
  validation layouts (seeds from 2,000,000, the run's seed's own). The tested step, per run: the
  earliest kept checkpoint whose validation success is within one half-width of the 95% Wilson
  interval of the run's best. Plateau check, per run and reported per arm: its last 3
  checkpoints each within 15 points of its best. Test layouts (30 per seed, from 1,000,000, the
  same for every arm of a seed: paired) choose nothing. A cell holds its training, validation
  curve, selection and test trials, so a stopped study loses at most one cell.
- Fair generalization on the main setting: the same canonical few-shot demos; tests under
  object_hue_30/90/180 (the manipulated object alone recoloured, the containers kept) and the
  held-out table textures table_marble/grid/dots (sim/appearance.py CONDITIONS); each of the 4
  arms also fine-tuned with the released colour jitter (brightness 0.3, contrast 0.4, saturation
  0.5, hue 0.08) at the point chosen without it, 3 seeds, every condition; retention = success
  under a condition / in-domain success, per arm.
- Both cameras on the main setting: the 4 arms on corner2 (their own selection and main stage;
  the pre-trained ones from p2250s0c2), in-domain.
- Analysis (studies/significance.py): per setting and camera, the old study's tests (ControlVLA
  against each arm, CMH stratified by seed, Holm over the arms); and one Holm family per
  question below (every pair on every setting of its scope, under each of its conditions), with
  the paired discordant counts and the per-seed differences, saying where seeds (n = 3) differ
  in sign.
- 64 px, batch 32, rollouts capped at 2.5x the task's longest demo (at most 500 steps).

Adjusted where the code forces it: the pipeline draws crop, rotation and colour jitter together
under `data.augment`; the jitter arms set rotation 0, and every run of the study (priors
included) takes `data.crop_scale` 1.0, under which the drawn crop is the whole frame, so the
jitter arms differ from the others by the colour jitter alone. The prior check evaluates on the
canonical scene (evaluation draws no corpus appearance), which no corpus holds: the prior and
its single-task scratch face the same shift.

Compute estimate, from the old study's rates (2.9 training steps/s per process at load 5, about
5 s per trial): priors 182,000 steps (17 h); prior check 16 runs (12 h of training, 3 h of
rollouts); selection 72 runs and main stage 56 more (98 h of training, 28 h of validation
rollouts, 9 h of test rollouts): about 170 h of process time, about 3.5 days on two shards.
Kept checkpoints: about 8 x 16 MB per run. `--status` re-estimates it from this study's own
measured rates as cells finish.

Launch (resumes per cell; `--status --shard 0/2` prints every planned cell, which shard holds
it and the time left; `--report` only regenerates the report from
docs/results/sim_decisive/trials.jsonl):
  controlvla study --config sim_decisive --shard 0/2 &  controlvla study --config sim_decisive --shard 1/2
"""

from controlvla_jax.sim import tasks
from controlvla_jax.studies.decisive.schema import DecisiveConfig, Prior, Question, Setting

OLD_CORPUS = tuple(t for t in tasks.ML45_TRAIN if "-wall" not in t and t != "disassemble-v3")[:24]
CONDITIONS = (
  "object_hue_30",
  "object_hue_90",
  "object_hue_180",
  "table_marble",
  "table_grid",
  "table_dots",
)
ARMS = ("controlvla", "no_object_branch", "branch_no_pretrain", "dp_scratch")


def get_config() -> DecisiveConfig:
  return DecisiveConfig(
    out_dir="runs/sim_decisive",
    results_dir="docs/results/sim_decisive",
    results_md="RESULTS.md",
    priors=(
      Prior("p2250s0", tasks.ML45_TRAIN, 50, seed=0),
      Prior("p2250s1", tasks.ML45_TRAIN, 50, seed=1),
      Prior("p2250s0c2", tasks.ML45_TRAIN, 50, seed=0, camera="corner2"),
      Prior("p900", tasks.ML45_TRAIN, 20),
      Prior("p240", OLD_CORPUS, 10),
    ),
    prior_check_tasks=("pick-place-v3", "door-open-v3", "coffee-push-v3", "peg-insert-side-v3"),
    settings=(
      Setting("bin-picking-v3", 5),
      Setting("hand-insert-v3", 10),
      Setting("box-close-v3", 10),
    ),
    spare_settings=(
      Setting("door-lock-v3", 5),
      Setting("door-unlock-v3", 5),
      Setting("box-close-v3", 5),
      Setting("hand-insert-v3", 5),
    ),
    variants=ARMS,
    seeds=(0, 1, 2),
    trials=30,
    conditions=CONDITIONS,
    cameras=("gripperPOV", "corner2"),
    image_size=64,
    batch_size=32,
    eval_max_steps=0,  # 2.5 x the task's longest demo
    collect_max_steps=500,
    num_videos=1,
    publish_priors=True,
    questions=(
      Question(
        "pretraining",
        "Does pre-training help few-shot adaptation once the prior is worth having?",
        (("controlvla", "branch_no_pretrain"), ("no_object_branch", "dp_scratch")),
      ),
      Question(
        "object_branch",
        "Does the object branch raise the ceiling (every arm at its plateau)?",
        (("controlvla", "no_object_branch"), ("branch_no_pretrain", "dp_scratch")),
      ),
      Question(
        "generalization",
        "Does an object-centric policy from a diverse prior hold under appearance change?",
        (
          ("controlvla+jitter", "no_object_branch+jitter"),
          ("controlvla+jitter", "dp_scratch+jitter"),
          ("controlvla", "no_object_branch"),
        ),
        scope="main",
        conditions=CONDITIONS,
      ),
      Question(
        "dose",
        "Does a larger prior help more?",
        (
          ("controlvla@p2250s0", "controlvla@p240"),
          ("no_object_branch@p2250s0", "no_object_branch@p240"),
        ),
        scope="main",
      ),
    ),
  )
