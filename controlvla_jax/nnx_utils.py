"""Small helpers over NNX modules and state shared by models, weights, training and tests.

A parameter is named by its path joined with "/" ("denoiser/layers/0/cross_attn/key/kernel"):
the name the trainable filter's regexes, the optimizer's labels, weight conversion and the
checkpoint checks all match against.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import jax
from flax import nnx

M = TypeVar("M", bound=nnx.Module)
R = TypeVar("R")


def path_str(path: Iterable[Any]) -> str:
  """An NNX state path (a tuple of keys and indices) as one "a/b/0/c" string."""
  return "/".join(str(k) for k in path)


def flat_state(state: nnx.State) -> dict[str, Any]:
  """{"a/b/c": leaf} for every leaf of `state`, in NNX's flat order."""
  return {path_str(p): v for p, v in nnx.to_flat_state(state)}


def value(leaf: Any) -> Any:
  """A flat state's leaf without its Variable box (an array, a ShapeDtypeStruct, a sharding)."""
  return leaf.get_value() if isinstance(leaf, nnx.Variable) else leaf


class InitRngs:
  """What `nnx.Rngs(params=key)` hands a module's constructor: `rngs.params()` is `key` folded
  with 0, 1, 2, ... (the same keys, bit for bit), counted in Python rather than in nnx's uint32
  Variable. Each write to that Variable under jit or eval_shape probes the new tracer's
  `.sharding`, whose AttributeError message walks every equation traced so far: a model built
  with nnx.Rngs traces in time quadratic in its number of parameters (half a tiny policy's
  creation, more for a larger one)."""

  def __init__(self, params: jax.Array):
    self.params = _Counted(params)


class _Counted:
  def __init__(self, key: jax.Array):
    self.key, self.count = key, 0

  def __call__(self) -> jax.Array:
    key = jax.random.fold_in(self.key, self.count)
    self.count += 1
    return key


def abstract(create: Callable[[jax.Array], M]) -> M:
  """The module `create(init_key)` builds, with jax.ShapeDtypeStruct leaves: nothing allocated.

  What restores, weight loads and sharding rules check against (`nnx.split` it for the graphdef
  and the abstract state). The key's value cannot matter: only shapes and dtypes come out.
  """
  return nnx.eval_shape(lambda: create(jax.random.key(0)))


def pure(graphdef: nnx.GraphDef, fn: Callable[..., R]) -> Callable[..., R]:
  """`fn(module, *args, **kwargs)` as a function of the module's state:
  `(state, *args, **kwargs) -> fn(nnx.merge(graphdef, state), *args, **kwargs)`.

  What a JAX transform (jax.jit, jax.checkpoint) takes in place of a module: the state is an
  argument, traced, sharded or donated like any other, and the graphdef a constant. Changes `fn`
  makes to the merged module are dropped with it.
  """

  def run(state: nnx.State, *args, **kwargs) -> R:
    return fn(nnx.merge(graphdef, state), *args, **kwargs)

  return run


def module_jit(method: Callable[..., R], **jit_kwargs) -> Callable[..., R]:
  """A bound method of an nnx.Module, jitted over the module's state as it is now (openpi's
  `module_jit`); called like the method.

  The module is split once, here, and its state passed to a plain jax.jit on every call (nnx.jit
  would walk the module graph each time). That state holds the module's own Variables: a value
  written into one (`w[...] = x`) is seen by the next call, a Variable or sub-module put in the
  place of one is not. `jit_kwargs` go to jax.jit; give static arguments by name
  (static_argnames): argument 0 of the jitted function is the state. The jax.jit function itself
  is the wrapper's `jitted` (to lower it, or to count its compiled shapes).
  """
  if not (inspect.ismethod(method) and isinstance(method.__self__, nnx.Module)):
    raise TypeError(f"module_jit takes a bound method of an nnx.Module, got {method!r}")
  graphdef, state = nnx.split(method.__self__)
  jitted = jax.jit(pure(graphdef, method.__func__), **jit_kwargs)

  @functools.wraps(method)
  def call(*args, **kwargs) -> R:
    return jitted(state, *args, **kwargs)

  call.jitted = jitted
  return call
