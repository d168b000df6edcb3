"""`tiny_finetune` at the depth of tiny_one_layer.py: the fine-tuning of the end-to-end study
tests (a fine-tune loads its pre-training's weights, so both have one layer)."""

from controlvla_jax import config as c


def get_config() -> c.ExperimentConfig:
  return c.get("tiny_finetune", ["model.vision.depth=1", "model.denoiser.depth=1"])
