"""TextEmbedder: each distinct text is encoded once, then served from memory or from disk."""

import subprocess
import sys

import numpy as np
import pytest

from controlvla_jax.text import embedder as embedder_lib
from controlvla_jax.text.embedder import TextEmbedder


def test_cached_embeddings_are_reused_not_recomputed(tmp_path):
  first = TextEmbedder("minilm", cache_dir=tmp_path)
  a = first(["pick up the green toy", "open the drawer", "pick up the green toy"])
  assert a.shape == (3, 384) and a.dtype == np.float32
  assert first.num_computed == 2
  np.testing.assert_array_equal(a[0], a[2])
  again = first(["open the drawer", "pick up the green toy"])
  assert first.num_computed == 2
  np.testing.assert_array_equal(again, a[[1, 0]])
  # A new process (here: instance) reads the disk cache and never loads the encoder.
  second = TextEmbedder("minilm", cache_dir=tmp_path)
  np.testing.assert_array_equal(second(["pick up the green toy", "open the drawer"]), a[:2])
  assert second.num_computed == 0 and second._tower is None
  # What it reads really is the disk entry: a doctored one comes back as it is.
  np.save(second._path("open the drawer"), np.full(384, 7.0, np.float32))
  third = TextEmbedder("minilm", cache_dir=tmp_path)
  np.testing.assert_array_equal(third("open the drawer")[0], 7.0)


def test_token_lengths_share_one_compiled_shape(tmp_path):
  embedder = TextEmbedder("minilm", cache_dir=tmp_path)
  embedder(["push"])
  compiled = embedder._tower._apply.jitted._cache_size()
  embedder(["push the red button twice"])  # another batch, length in the same bucket of 16
  assert embedder.num_computed == 2 and embedder._tower._apply.jitted._cache_size() == compiled
  # Another embedder of the same files in this process shares the loaded encoder (and its
  # compiles): a second run in one process does not load MiniLM again.
  assert TextEmbedder("minilm", cache_dir=tmp_path / "other")._load() is embedder._tower
  assert [embedder_lib._bucket(n, 256) for n in (1, 16, 17, 200, 300)] == [16, 16, 32, 256, 256]
  assert [embedder_lib._bucket(n, 64, start=1) for n in (1, 3, 64)] == [1, 4, 64]


def test_empty_input_and_bad_kinds(tmp_path):
  embedder = TextEmbedder("minilm", cache_dir=tmp_path)
  assert embedder([]).shape == (0, 384)
  with pytest.raises(ValueError, match="unknown text encoder"):
    TextEmbedder("t5", cache_dir=tmp_path)
  with pytest.raises(FileNotFoundError, match="tokenizer.json"):
    TextEmbedder("clip", cache_dir=tmp_path, weights=tmp_path / "nothing_here")


def test_import_is_light():
  # Serving cached embeddings needs neither JAX nor TensorFlow: importing the embedder loads neither.
  code = (
    "import sys, controlvla_jax.text.embedder; "
    "print(sorted(m for m in ('jax', 'flax', 'tensorflow', 'torch') if m in sys.modules))"
  )
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
  assert out.stdout.strip() == "[]"
