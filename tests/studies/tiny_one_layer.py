"""`tiny` with one ViT block and one decoder layer: the pre-training (and a sweep's base) of the
end-to-end study tests. What a study does with its runs does not depend on depth, and one layer
halves the tracing of each training and each evaluation."""

from controlvla_jax import config as c


def get_config() -> c.ExperimentConfig:
  return c.get("tiny", ["model.vision.depth=1", "model.denoiser.depth=1"])
