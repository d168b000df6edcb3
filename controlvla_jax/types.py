"""The one observation / batch type shared by the data pipeline, the model and the server.

Shapes use these letters:
  B    batch
  T_o  observation horizon (frames of history, 2 in the paper)
  T_a  action horizon (actions per chunk, 16 in the paper)
  H, W image height and width at the model's resolution (224 in the paper)
  N    objects of the task (object masks; 0 when the policy has no object branch)
  D_p  proprio dimension, D_a action dimension, D_t text-embedding dimension

Everything here is a pytree (flax.struct), so a Batch can be passed straight through `jax.jit`,
sharded with `jax.device_put`, and built from NumPy arrays without copies. The server's requests
travel as serving/request.py's unbatched types and are stacked into an Observation by its sampler.
"""

from __future__ import annotations

import flax.struct
import jax
import numpy as np
from jaxtyping import Bool, Float, UInt8, jaxtyped

# jax.Array or np.ndarray: the pipeline builds NumPy, the model receives jax.Array.
Array = np.ndarray | jax.Array


@flax.struct.dataclass
class Observation:
  """What the policy sees at one decision point.

  Attributes:
    image: uint8 [B, T_o, H, W, 3]; the wrist camera, oldest frame first. The model scales and
      normalizes it itself, so the server and the pipeline hand over raw pixels.
    proprio: float32 [B, T_o, D_p]; end-effector pose + gripper, already normalized.
    text_embedding: float32 [B, D_t]; the frozen text encoder's embedding of the instruction.
    object_masks: uint8 [B, T_o, N, H, W] with values in {0, 1}, or None when the policy has no
      object branch. An all-zero mask means "object not visible" and is encoded as empty.
  """

  image: UInt8[Array, "B T_o H W 3"]
  proprio: Float[Array, "B T_o D_p"]
  text_embedding: Float[Array, "B D_t"]
  object_masks: UInt8[Array, "B T_o N H W"] | None = None

  @property
  def batch_size(self) -> int:
    return self.image.shape[0]


@flax.struct.dataclass
class Batch:
  """One training batch.

  Attributes:
    observation: the Observation at the current step (the last of the T_o frames).
    actions: float32 [B, T_a, D_a]; normalized to [-1, 1], the current step first.
    action_is_pad: bool [B, T_a]; True where the window ran past the episode's end, so the
      diffusion loss ignores that action.
  """

  observation: Observation
  actions: Float[Array, "B T_a D_a"]
  action_is_pad: Bool[Array, "B T_a"]


def check(x: Observation | Batch) -> Observation | Batch:
  """Raises a TypeCheckError where `x`'s fields disagree with the shapes above (dtype, rank, or a
  letter of two fields with different sizes: B, T_o, H, W, ...); returns `x`. Runs on concrete
  arrays (the tests run it on the pipeline's and the model's batches); the annotations above are
  what it checks. Needs beartype (the `test` extra)."""
  from beartype import beartype

  obs, batch = (x.observation, x) if isinstance(x, Batch) else (x, None)
  jaxtyped(typechecker=beartype)(_fields)(
    obs.image,
    obs.proprio,
    obs.text_embedding,
    obs.object_masks,
    None if batch is None else batch.actions,
    None if batch is None else batch.action_is_pad,
  )
  return x


def _fields(
  image: UInt8[Array, "B T_o H W 3"],
  proprio: Float[Array, "B T_o D_p"],
  text_embedding: Float[Array, "B D_t"],
  object_masks: UInt8[Array, "B T_o N H W"] | None,
  actions: Float[Array, "B T_a D_a"] | None,
  action_is_pad: Bool[Array, "B T_a"] | None,
) -> None:
  del image, proprio, text_embedding, object_masks, actions, action_is_pad
