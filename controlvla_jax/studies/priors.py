"""A study's pre-trained policies, kept with its results.

Pre-training is the study's most expensive step (15,000 steps: about 90 minutes on two CPU cores)
and the one every pre-trained arm shares. A study with `publish_priors` keeps each finished
pre-training under `<results_dir>/priors/<head>/`: the final step's EMA policy (the orbax `policy`
and `data` items, without the optimizer state), config.json, norm_stats.json, the loss curve, and
prior.json (the step, a fingerprint of the weights, the training time). That folder is a run
directory the trainer and the server read like any other. A later run of the study, on this
machine or another one whose `runs/` is empty, fine-tunes from it instead of pre-training again,
so every cell of the study starts from the same weights; each trial line names the fingerprint of
the prior its arm started from (`prior`).

A kept prior is used only while the study would pre-train it the same way: its config must equal
the one the study builds now (the run folder aside). Otherwise it is refused with the keys that
differ; delete the folder to pre-train again.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import shutil

from controlvla_jax import config as config_lib, provenance
from controlvla_jax.errors import UserError

RECORD = "prior.json"
_CACHE = "fingerprint.json"  # a run's fingerprint per step, so it is computed once


def kept_dir(results: pathlib.Path, head: str) -> pathlib.Path:
  return pathlib.Path(results) / "priors" / head


def fingerprint(run: str | pathlib.Path) -> str:
  """sha256 (first 16 hex digits) of the newest policy of a run: every parameter's path, dtype,
  shape and bytes, in path order. Equal weights give equal fingerprints on any machine."""
  run = pathlib.Path(run)
  if (run / RECORD).exists():
    return json.loads((run / RECORD).read_text())["fingerprint"]
  step = final_step(run)
  cache = run / _CACHE
  known = json.loads(cache.read_text()) if cache.exists() else {}
  if str(step) not in known:
    known[str(step)] = _hash_policy(run, step)
    cache.write_text(json.dumps(known))
  return known[str(step)]


def _hash_policy(run: pathlib.Path, step: int) -> str:
  # JAX, Flax and the checkpoint stack: only where a policy is hashed (the status reads no prior).
  import jax
  import numpy as np
  from flax import nnx

  from controlvla_jax.training import checkpoints

  _, module, _, _ = checkpoints.load_policy(run, step)
  leaves = jax.tree_util.tree_leaves_with_path(nnx.state(module, nnx.Param))
  h = hashlib.sha256()
  for path, x in sorted(leaves, key=lambda kv: jax.tree_util.keystr(kv[0])):
    a = np.asarray(x)
    h.update(f"{jax.tree_util.keystr(path)}|{a.dtype}|{a.shape}|".encode())
    h.update(np.ascontiguousarray(a).tobytes())
  return h.hexdigest()[:16]


def newest_step(run: pathlib.Path) -> int:
  """The step of the run's newest finished checkpoint (0 without one)."""
  ckpts = pathlib.Path(run) / "checkpoints"
  steps = [int(p.name) for p in ckpts.iterdir() if p.name.isdigit()] if ckpts.exists() else []
  return max(steps, default=0)


def final_step(run: pathlib.Path) -> int:
  """The step of the run's newest checkpoint; refused (UserError) without one."""
  if not (step := newest_step(run)):
    raise UserError(f"{run} holds no checkpoint", "pre-train it first")
  return step


def _comparable(cfg) -> dict:
  """The config as a dict without what names places (the run folder, the data folder)."""
  d = config_lib.to_dict(cfg)
  d["train"].pop("workdir", None)
  for spec in d["data"]["datasets"]:
    spec.pop("data_dir", None)
  return d


def _differences(a, b, prefix: str = "") -> list[str]:
  if isinstance(a, dict) and isinstance(b, dict):
    out = []
    for k in sorted(set(a) | set(b)):
      out += _differences(a.get(k), b.get(k), f"{prefix}{k}.")
    return out
  return [] if a == b else [prefix.rstrip(".")]


def find(results: pathlib.Path, head: str, cfg) -> pathlib.Path | None:
  """The kept prior of `head`, if there is one; refused (UserError) if `cfg`, the pre-training
  the study would run now, is not the one it was trained with."""
  kept = kept_dir(results, head)
  if not (kept / RECORD).exists():
    return None
  from controlvla_jax.training import rundir  # imports JAX (see `_hash_policy`)

  stored, _ = rundir.read_config(kept)
  diff = _differences(_comparable(stored), _comparable(cfg))
  if diff:
    raise UserError(
      f"the kept prior {kept} was pre-trained with another config ({', '.join(diff[:8])}"
      f"{' ...' if len(diff) > 8 else ''} differ)",
      f"restore the study's pre-training config, or delete {kept} to pre-train again",
    )
  return kept


def publish(results: pathlib.Path, head: str, run: pathlib.Path, extra: dict | None = None):
  """Keeps the finished pre-training `run` as the study's prior of `head` (see the module doc);
  returns the folder. A prior already kept is left as it is."""
  run = pathlib.Path(run)
  kept = kept_dir(results, head)
  if (kept / RECORD).exists():
    return kept
  step = final_step(run)
  tmp = kept.with_name(kept.name + ".tmp")
  shutil.rmtree(tmp, ignore_errors=True)
  src = run / "checkpoints" / str(step)
  dst = tmp / "checkpoints" / str(step)
  dst.mkdir(parents=True)
  # Not the optimizer's moments and raw weights (`state`), and not orbax's commit markers, which
  # name the folder the step was written to; a local restore does not read them.
  skip = shutil.ignore_patterns("commit_success.txt")
  for item in src.iterdir():
    if item.name == "state" or item.name == "commit_success.txt":
      continue
    if item.is_dir():
      shutil.copytree(item, dst / item.name, ignore=skip)
    else:
      shutil.copy2(item, dst / item.name)
  for name in ("config.json", "norm_stats.json", "loss.png", "train_seconds.json"):
    if (run / name).exists():
      shutil.copy2(run / name, tmp / name)
  # The weights are repeatable on one host and software, not across them
  # (studies/probes/determinism.py): record both, so that a later pre-training can be told apart.
  record = {"head": head, "step": step, "fingerprint": fingerprint(run), **(extra or {})}
  record |= {"machine": provenance.machine(), "versions": provenance.versions()}
  (tmp / RECORD).write_text(json.dumps(record, indent=1) + "\n")
  if _hash_policy(tmp, step) != record["fingerprint"]:
    raise RuntimeError(f"the copy of {run} in {tmp} does not restore the same weights")
  shutil.rmtree(kept, ignore_errors=True)
  tmp.rename(kept)
  return kept
