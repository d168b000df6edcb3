"""The schedules the optimizer returns are the ones its groups step with (the train step logs
the default group's from them)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from controlvla_jax.config import OptimizerConfig
from controlvla_jax.training import optimizer


def test_each_group_steps_with_the_schedule_it_returns():
  cfg = OptimizerConfig(lr=1e-3, vision_lr=2e-5, warmup_steps=4, weight_decay=0.0)
  params = nnx.State(
    {"vision": {"w": nnx.Param(jnp.zeros(3))}, "head": {"w": nnx.Param(jnp.zeros(3))}}
  )
  opt = optimizer.make(cfg, 100, params)
  grads = jax.tree.map(lambda p: jnp.array([1.0, -2.0, 0.5]), params)
  state = opt.tx.init(params)
  for step in range(6):  # through the warm-up into the decay
    updates, state = opt.tx.update(grads, state, params)
    # AdamW's update of a constant gradient is -lr(step) * sign(g) (the groups differ 50x)
    for group, key in (("default", "head"), ("vision", "vision")):
      want = -opt.schedules[group](step) * np.sign([1.0, -2.0, 0.5])
      np.testing.assert_allclose(
        updates[key]["w"][...], want, rtol=1e-4, atol=1e-12
      )  # f32 bias correction
  assert opt.schedules["default"](2) == optimizer.schedule(cfg.lr, cfg, 100)(2) > 0
  assert isinstance(opt.tx, optax.GradientTransformation)


def test_a_constant_schedule_holds_the_peak_after_the_warm_up():
  cfg = OptimizerConfig(lr=1e-3, warmup_steps=4, schedule="constant")
  constant = optimizer.schedule(cfg.lr, cfg, 100)
  cosine = optimizer.schedule(cfg.lr, OptimizerConfig(lr=1e-3, warmup_steps=4), 100)
  np.testing.assert_allclose(
    [float(constant(s)) for s in (0, 2, 4, 50, 99)], [0, 5e-4, 1e-3, 1e-3, 1e-3], rtol=1e-6
  )
  assert float(cosine(50)) < 1e-3 and float(cosine(2)) == float(constant(2))
