"""From the CLI: `controlvla stats` writes the file `controlvla pretrain --stats` trains with; the
checkpoint keeps its hash; a resume with other statistics and a server given other statistics
are both refused with a clear error."""

import json

import numpy as np
import pytest

from controlvla_jax import cli
from controlvla_jax.data import normalize, stats as stats_lib
from controlvla_jax.errors import UserError
from controlvla_jax.serving import policy as serving
from controlvla_jax.training import checkpoints


@pytest.mark.slow
def test_stats_file_to_pretrain_to_server(droidlike_dir, tmp_path, capsys):
  out, run = tmp_path / "droidlike_stats.json", tmp_path / "run"
  data = ["--data-dir", str(droidlike_dir), "--dataset", "droidlike"]
  assert cli.main(["stats", *data, "--out", str(out), "--no-progress"]) == 0
  printed = capsys.readouterr().out
  assert f"pretrain --stats {out}" in printed
  assert "degenerate dimension (no range; passed through unscaled): proprio[2]" in printed  # z
  sets = [
    "--set",
    "train.checkpoint_every=2",
    "data.batch_size=2",
    "model.vision.depth=1",
    "model.denoiser.depth=1",
    f"data.text_cache_dir={tmp_path / 'tc'}",
  ]
  train = ["pretrain", "--config", "tiny", "--workdir", str(run), *data, "--no-progress", *sets]
  assert cli.main([*train, "train.steps=2", "--stats", str(out)]) == 0
  assert json.loads((run / "norm_stats.json").read_text()) == json.loads(out.read_text())
  given = normalize.NormStats.load(out)
  mngr = checkpoints.manager(run)
  try:
    assert checkpoints.restore_data(mngr, 2)["stats_hash"] == stats_lib.fingerprint(given)
  finally:
    mngr.close()
  policy, _ = serving.from_run(str(run))  # the run's own statistics serve
  assert policy.norm_stats.to_json() == given.to_json()

  p = given.proprio
  other = normalize.NormStats(
    given.actions,
    normalize.Stats(p.mean, p.std, p.q01, p.q99, p.count, p.min, np.asarray(p.max) + 0.5),
    given.action_space,
  )
  other.save(tmp_path / "elsewhere" / "norm_stats.json")
  capsys.readouterr()
  assert cli.main([*train, "train.steps=4", "--stats", str(tmp_path / "elsewhere")]) == 2
  assert "this run's statistics (hash" in capsys.readouterr().err  # --stats RUN_DIR works too
  other.save(run / "norm_stats.json")
  with pytest.raises(
    UserError,
    match=r"norm_stats.json \(hash [0-9a-f]+\) are not the ones the "
    r"checkpoint at step 2 was trained with",
  ):
    serving.from_run(str(run))
