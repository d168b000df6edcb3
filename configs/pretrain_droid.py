"""The paper's pre-training on DROID 1.0.1 (RLDS), CLIP ViT-B/16 wrist-camera features.

Put DROID where `data_dir` points (gs://gresearch/robotics/droid/1.0.1 copied locally, or any
mount holding droid/1.0.1/), and the converted CLIP weights where `model.vision.weights` points
(`controlvla convert-weights --input ViT-B-16.pt --layout openai --out weights/clip_vit_b16`).

Launch, one host:
  controlvla pretrain --config pretrain_droid --set data.datasets='[{"name":"droid","data_dir":"/data/droid"}]'
TPU pod / SLURM: launch/tpu_pod.sh pretrain_droid, sbatch launch/slurm.sbatch pretrain_droid
"""

from controlvla_jax import config as c
from controlvla_jax.experiments import RELEASED_PRETRAIN_DATA
from controlvla_jax.models import config as mc


def get_config() -> c.ExperimentConfig:
  return c.ExperimentConfig(
    model=mc.paper(vision=mc.VisionConfig(weights="weights/clip_vit_b16")),
    data=c.DataConfig(
      datasets=(c.DatasetSpec(name="droid", data_dir="data/droid"),),
      image_key="wrist_image_left",
      success_only=True,
      filter_idle=True,  # the still steps at the start and end of each teleoperated episode
      **RELEASED_PRETRAIN_DATA,
      batch_size=256,
      shuffle_buffer=100_000,
    ),
    # The released pre-training config uses 3e-4 for the denoiser.
    optim=c.OptimizerConfig(lr=3e-4, vision_lr=3e-5, warmup_steps=2000),
    train=c.TrainConfig(
      steps=200_000,
      log_every=100,
      checkpoint_every=5000,
      keep_checkpoints=3,
      workdir="runs/pretrain_droid",
      fsdp=8,
      policy_weights="raw",  # the released fine-tuning starts from the raw model
    ),
  )
