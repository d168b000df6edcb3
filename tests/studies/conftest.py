"""TensorFlow is imported here, at collection time, before anything renders: Mesa's software GL
and TensorFlow carry separate LLVM copies, and a process that renders first and imports
TensorFlow afterwards crashes (see `sim/camera.py`). The other order is safe."""

from __future__ import annotations

from controlvla_jax.data import rlds

rlds.import_tf()
