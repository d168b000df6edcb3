"""What a command prints: our own status lines, and the libraries' only with --verbose.

orbax, absl and JAX log through Python's logging (set to ERROR here); TensorFlow 2.21 also writes
C++ lines to stderr while it loads ("oneDNN custom operations are on", "All log messages before
absl::InitializeLog()") that no environment variable turns off, so the commands that read data
load it with stderr pointed elsewhere.
"""

from __future__ import annotations

import logging
import os
import sys


def configure(verbose: bool) -> None:
  """Our INFO lines; the libraries' INFO and WARNING lines only when `verbose`."""
  if not verbose:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # before TensorFlow loads
    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
  logging.basicConfig(
    level=logging.INFO if verbose else logging.WARNING,
    format="%(levelname)s %(name)s: %(message)s" if verbose else "%(message)s",
  )
  logging.getLogger("controlvla_jax").setLevel(logging.INFO)
  if not verbose:
    for name in ("absl", "orbax", "tensorflow", "jax"):
      logging.getLogger(name).setLevel(logging.ERROR)


def load_tensorflow(verbose: bool) -> None:
  """Imports TensorFlow (GPUs hidden, as the pipeline wants it) without its C++ start-up lines,
  and turns TFDS's progress bars off."""
  from controlvla_jax.data import rlds

  if verbose or "tensorflow" in sys.modules:
    rlds.import_tf()
    return
  import tensorflow_datasets as tfds

  tfds.disable_progress_bar()  # TFDS's "Generating splits", "Shuffling" bars while writing
  sys.stderr.flush()
  saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
  os.dup2(null, 2)
  try:
    rlds.import_tf().constant(0)  # the first op loads the last of its libraries
  finally:
    os.dup2(saved, 2)
    os.close(saved)
    os.close(null)
