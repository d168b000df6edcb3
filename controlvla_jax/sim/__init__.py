"""Meta-World simulation: the environment wrapper, scripted demos, their collection, replay and
closed-loop evaluation. The study, sweeps and delay study built on it live in studies/; nothing
here imports them.

  tasks.py     task registry: instruction and mask objects per task (no heavy imports)
  camera.py    offscreen RGB and segmentation rendering of Meta-World cameras
  culling.py   exact view-frustum culling of a scene before it is drawn (no pixel changes)
  scene_geoms.py  a NumPy view of a scene's geom array (read and move entries in bulk)
  pose.py      the hand pose and gripper in DROID's conventions
  env.py       MetaWorldEnv: reproducible layouts, DROID observations, absolute-target actions
  expert.py    one scripted-expert demo, recorded step by step
  staging.py   per-episode files that make collection resumable
  workers.py   parallel collection processes
  collect.py   demos -> DROID-schema RLDS dataset + manifest (`controlvla collect`)
  perturb.py   appearance perturbations (object and table colours)
  appearance.py  per-episode appearances for corpora and graded tests
  masks.py     ground-truth object masks from MuJoCo segmentation
  replay.py    a demo's actions replayed in the environment
  evaluate.py  closed-loop evaluation through the policy server (`controlvla eval`)
  smoothness.py  jerk, seam jump and time to success of an executed trajectory
  delayed.py   evaluation with inference delay: sync, async and real-time chunking
  video.py     rollout videos

Modules that import MuJoCo default MUJOCO_GL to "egl" (headless) first.
"""
