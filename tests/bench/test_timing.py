"""The benchmarks' step driver feeds each train step the state the previous one returned."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from controlvla_jax.bench import timing


@functools.partial(jax.jit, donate_argnums=0)
def _step(state, batch):
  return state + batch, {"loss": jnp.sum(state)}


def test_train_steps_thread_the_state_through_a_donating_step():
  batch = jnp.arange(3.0)
  steps = timing.TrainSteps(_step, jnp.zeros(3), batch)
  for _ in range(3):
    steps()
  np.testing.assert_array_equal(steps.state, 3 * np.arange(3.0))
  t, state = timing.time_train_steps(_step, steps.state, batch, repeats=2, warmup=1)
  np.testing.assert_array_equal(state, 6 * np.arange(3.0))
  assert t["n"] == 2
