"""Faults a run survives: a damaged newest checkpoint, a step half-written when the process was
killed, a refused resume; each leaves a run directory that every rerun finishes."""

import errno
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from controlvla_jax import cli, config as config_lib
from controlvla_jax.errors import UserError
from controlvla_jax.serving.policy import identity_norm_stats
from controlvla_jax.training import metrics as metrics_lib, peers, trainer

SETS = [
  "model.vision.depth=1",  # the faults do not depend on depth; one layer halves the tracing
  "model.denoiser.depth=1",
  "train.steps=4",
  "train.log_every=1",
  "train.checkpoint_every=2",
  "train.keep_checkpoints=3",
  "data.batch_size=2",
  "optim.warmup_steps=1",
  # A schedule that does not depend on train.steps: the 4- and 6-step runs below, in this process
  # and in the workers, are one program, compiled once and then read from the compile cache.
  "optim.schedule=constant",
  # Fake batches, no TensorFlow: its import for the TensorBoard mirror would cost a worker about
  # as much CPU as its training (metrics.jsonl still has every record).
  "train.tensorboard=false",
]


def tiny_cfg(workdir, *sets):
  return config_lib.get("tiny", [*SETS, f"train.workdir={workdir}", *sets])


def batches_of(cfg, nan_at: int | None = None):
  """Fake batches that depend only on the step (a resumed run sees what an uninterrupted one
  does); with `nan_at`, that step's batch has a NaN action."""

  def batches(start):
    step = start
    while True:
      b = cfg.model.fake_batch(cfg.data.batch_size, seed=step)
      if step == nan_at:
        actions = np.array(b.actions, np.float32)
        actions.flat[0] = np.nan
        b = b.replace(actions=actions)
      yield b
      step += 1

  return batches


def run(cfg, batches=None):
  return jax.device_get(
    trainer.train(
      cfg,
      "pretrain",
      batches=batches or batches_of(cfg),
      stats=identity_norm_stats(cfg.model),
      progress=False,
    )
  )


def steps(workdir: pathlib.Path) -> list[int]:
  return sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())


def logged_steps(workdir: pathlib.Path) -> list[int]:
  return [json.loads(line)["step"] for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def same(a, b) -> bool:
  leaves = lambda t: [np.asarray(x).tobytes() for x in jax.tree.leaves(t)]
  return leaves(a) == leaves(b)


def tree(root: pathlib.Path) -> dict[str, bytes | None]:
  """Every path under `root` with its bytes (None for folders)."""
  return {
    str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
    for p in sorted(root.rglob("*"))
  }


# What each fault cost, for docs/reliability.md: with CONTROLVLA_FAULT_RECORDS=FILE (a JSON list,
# docs/reliability/faults.json) each test below writes its record there, replacing the one of the
# same fault; fault_report draws and tables that file.
RECORDS = os.environ.get("CONTROLVLA_FAULT_RECORDS")


def record(fault: str, test: str, reached: int, resumed: int, bound: int, workdir) -> None:
  """steps redone = the steps the run had completed when the fault hit (`reached`) minus the
  step its rerun resumed from; corrupt files = those in `workdir` that do not read back."""
  if not RECORDS:
    return
  path = pathlib.Path(RECORDS)
  rows = json.loads(path.read_text()) if path.exists() else []
  row = dict(
    fault=fault,
    test=test,
    steps_redone=reached - resumed,
    bound=bound,
    corrupt_files=unreadable(pathlib.Path(workdir)),
  )
  same_fault = [i for i, r in enumerate(rows) if r["fault"] == fault]
  if same_fault:
    rows[same_fault[0]] = row
  else:
    rows.append(row)
  path.write_text("[\n" + ",\n".join("  " + json.dumps(r) for r in rows) + "\n]\n")


def unreadable(workdir: pathlib.Path) -> int:
  """Files of a run that a rerun reads and that do not read back: metrics lines that do not
  parse, checkpoints whose policy does not restore or holds a non-finite value."""
  from controlvla_jax.training import checkpoints

  bad, log = 0, workdir / "metrics.jsonl"
  for line in log.read_text().splitlines() if log.exists() else []:
    try:
      json.loads(line)
    except ValueError:
      bad += 1
  for step in steps(workdir):
    try:
      _, model, _, _ = checkpoints.load_policy(workdir, step)
    except Exception:
      bad += 1
      continue
    bad += not all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(nnx_state(model)))
  return bad


def newest(workdir: pathlib.Path) -> int:
  return (steps(workdir) or [0])[-1] if (workdir / "checkpoints").exists() else 0


def last_logged(workdir: pathlib.Path) -> int:
  path = workdir / "metrics.jsonl"
  return max([r["step"] for r in metrics_lib.read_rows(path)] or [0]) if path.exists() else 0


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
  """An uninterrupted 4-step run with checkpoints at steps 2 and 4."""
  workdir = tmp_path_factory.mktemp("straight")
  return workdir, run(tiny_cfg(workdir))


def clone(straight, dst: pathlib.Path):
  shutil.copytree(straight[0], dst)
  return tiny_cfg(dst)


def test_a_damaged_newest_checkpoint_is_set_aside_and_every_rerun_finishes(
  straight, tmp_path, capsys
):
  cfg, workdir = clone(straight, tmp_path / "run"), tmp_path / "run"
  victim = max(
    (p for p in (workdir / "checkpoints" / "4" / "state").rglob("*") if p.is_file()),
    key=lambda p: p.stat().st_size,
  )
  cut = victim.read_bytes()[: victim.stat().st_size // 2]
  victim.write_bytes(cut)
  capsys.readouterr()

  first = run(cfg)
  assert "resumed from step 2" in capsys.readouterr().out
  broken = workdir / "broken_checkpoints"
  assert sorted(p.name for p in broken.iterdir()) == ["4", "4.error.txt"]
  assert (broken / "4" / victim.relative_to(workdir / "checkpoints" / "4")).read_bytes() == cut
  assert steps(workdir) == [2, 4] and int(first.step) == 4
  assert same(first, straight[1])  # resumed from step 2, bit for bit the uninterrupted run

  second = run(cfg)
  assert "resumed from step 4" in capsys.readouterr().out
  assert sorted(p.name for p in broken.iterdir()) == ["4", "4.error.txt"]
  assert same(second, straight[1])
  assert logged_steps(workdir) == [1, 2, 3, 4]  # no step twice after the resume


def test_a_run_without_its_tensorboard_mirror_keeps_every_record(straight):
  """train.tensorboard=false (these runs): no tensorboard/ folder, metrics.jsonl complete."""
  workdir, _ = straight
  assert not (workdir / "tensorboard").exists()
  assert logged_steps(workdir) == [1, 2, 3, 4]


def test_a_step_half_written_when_killed_is_ignored(straight, tmp_path):
  """What kill -9 during an async save leaves: orbax's temporary folder, never renamed."""
  cfg, workdir = clone(straight, tmp_path / "run"), tmp_path / "run"
  ckpt = workdir / "checkpoints"
  half = ckpt / "4.orbax-checkpoint-tmp-1797400000000000"
  (ckpt / "4").rename(half)
  for p in half.rglob("commit_success.txt"):
    p.unlink()
  for _ in range(2):
    assert same(run(cfg), straight[1])
    assert steps(workdir) == [2, 4] and not (workdir / "broken_checkpoints").exists()


def test_a_run_killed_during_a_save_resumes_and_finishes(tmp_path):
  """A separate process (fault_worker.py) trains and kills itself (SIGKILL) right after the
  step-4 save has been started (orbax saves asynchronously), whatever that save had written by
  then: every rerun finishes."""
  workdir = tmp_path / "run"
  p = worker(workdir, "--steps", "6", "--die-at", "4")
  out, _ = p.communicate(timeout=600)
  assert p.returncode == -9, out[-3000:]
  assert 2 in steps(workdir)  # step 4 is there or not, whichever the kill left
  for _ in range(2):
    final = run(tiny_cfg(workdir, "train.steps=6"))
    assert int(final.step) == 6 and steps(workdir)[-1] == 6
  assert logged_steps(workdir) == [1, 2, 3, 4, 5, 6]


def test_a_resume_with_another_model_is_refused_and_touches_nothing(straight, tmp_path, capsys):
  clone(straight, tmp_path / "run")
  workdir, data = tmp_path / "run", tmp_path / "data"
  (data / "pre" / "1.0.1").mkdir(parents=True)  # present: the refusal must not depend on data
  (data / "pre" / "1.0.1" / "dataset_info.json").write_text("{}")
  before = tree(workdir)
  argv = [
    "pretrain",
    "--config",
    "tiny",
    "--workdir",
    str(workdir),
    "--data-dir",
    str(data),
    "--dataset",
    "pre",
    "--set",
    "model.denoiser.depth=3",
    "train.steps=8",
  ]
  assert cli.main(argv) == 2
  err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
  assert len(err) == 1 and "model.denoiser.depth is 1 there, 3 here" in err[0], err
  assert "train.steps" not in err[0]  # only the keys that a resume may not change
  assert tree(workdir) == before


def test_a_metrics_line_cut_short_by_a_kill_is_dropped_on_resume(tmp_path):
  path = tmp_path / "metrics.jsonl"
  path.write_text('{"step": 1, "loss": 1.0}\n{"step": 2, "loss": 0.9}\n{"step": 3, "lo')
  metrics_lib.drop_after(path, 2)
  assert path.read_text() == '{"step": 1, "loss": 1.0}\n{"step": 2, "loss": 0.9}\n'
  metrics_lib.drop_after(path, 2)  # nothing to drop: the file is left as it is
  assert [r["step"] for r in metrics_lib.read_rows(path)] == [1, 2]


def test_a_resume_whose_state_no_longer_fits_names_the_changed_keys(tmp_path):
  """finetune.mode decides which tensors have optimizer state: a resume that changes it cannot
  restore the run's checkpoints, and says which of its changes is why (nothing is written)."""
  sets = [
    *SETS[:2],
    "train.steps=2",
    "train.checkpoint_every=2",
    "data.batch_size=2",
    f"train.workdir={tmp_path}",
    "finetune.use_pretrained=False",
  ]
  branch = config_lib.get("tiny_finetune", [*sets, "finetune.mode=branch"])
  trainer.train(
    branch,
    "finetune",
    batches=batches_of(branch),
    stats=identity_norm_stats(branch.model),
    progress=False,
  )
  before = tree(tmp_path)
  full = config_lib.override(branch, ["finetune.mode=full"])
  with pytest.raises(config_lib.UserError) as e:
    trainer.train(
      full,
      "finetune",
      batches=batches_of(full),
      stats=identity_norm_stats(full.model),
      progress=False,
    )
  assert "does not match" in e.value.message and "finetune.mode: 'branch' -> 'full'" in e.value.hint
  assert tree(tmp_path) == before


def test_keep_period_keeps_its_multiples_beside_the_newest(tmp_path):
  cfg = tiny_cfg(
    tmp_path,
    "train.steps=6",
    "train.keep_checkpoints=1",
    "train.keep_period=4",
  )
  run(cfg)
  assert steps(tmp_path) == [4, 6]  # 2 goes; the multiple of 4 stays beside the newest


def test_a_keep_period_that_is_never_written_is_refused(tmp_path):
  with pytest.raises(UserError, match="keep_period 3 is not 0 or a multiple"):
    config_lib.validate(tiny_cfg(tmp_path, "train.keep_period=3"))


# Preemption: real signals to a real training process (fault_worker.py), sent when it asks for
# a step's batch; the worker waits there, so the signal lands inside that step.
WORKER = pathlib.Path(__file__).with_name("fault_worker.py")


def worker(workdir: pathlib.Path, *args: str) -> subprocess.Popen:
  env = {
    **os.environ,
    "JAX_PLATFORMS": "cpu",
    "CONTROLVLA_TEST_JAX_CACHE": str(jax.config.jax_compilation_cache_dir or ""),
  }
  env["XLA_FLAGS"] = os.environ.get("CONTROLVLA_TEST_XLA_FLAGS", "")
  return subprocess.Popen(
    [sys.executable, str(WORKER), "--workdir", str(workdir), *args],
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
    env=env,
  )


def read_until(proc: subprocess.Popen, start: str) -> list[str]:
  """The worker's output up to the first line that starts with `start` (fails if it ends first)."""
  seen = []
  for got in proc.stdout:
    seen.append(got.rstrip("\n"))
    if seen[-1].startswith(start):
      return seen
  raise AssertionError(f"{start!r} never came; output:\n" + "\n".join(seen[-40:]))


def test_sigterm_checkpoints_and_resumes(straight, tmp_path):
  """SIGTERM during step 3 (checkpoints every 2): the step finishes, is saved with its data
  position, the process exits 0 with one line; the resumed run's state and losses are the
  uninterrupted run's."""
  workdir = tmp_path / "run"
  p = worker(workdir, "--pause-at", "2", "--pause", "5")
  read_until(p, "BATCH 2")
  p.send_signal(signal.SIGTERM)
  assert (
    read_until(p, "SIGTERM: ")[-1] == "SIGTERM: stopping after this step, with a checkpoint of it"
  )
  out, _ = p.communicate(timeout=600)
  assert p.returncode == 0, out[-3000:]
  said = [line for line in out.splitlines() if line.startswith("stopped by")]
  assert len(said) == 1 and said[0].startswith("stopped by SIGTERM after step 3: checkpoint 3 "), (
    out
  )
  assert "rerun the same command to resume" in said[0] and "FINISHED" not in out
  assert steps(workdir) == [2, 3]  # step 3 is the preemption's: nothing lost beyond it
  assert logged_steps(workdir) == [1, 2, 3]
  reached, saved = last_logged(workdir), newest(workdir)
  resumed = run(tiny_cfg(workdir))
  assert same(resumed, straight[1])
  assert [r["loss"] for r in metrics_lib.read_rows(workdir / "metrics.jsonl")] == [
    r["loss"] for r in metrics_lib.read_rows(straight[0] / "metrics.jsonl")
  ]
  record(
    "SIGTERM inside step 3", "test_sigterm_checkpoints_and_resumes", reached, saved, 0, workdir
  )


def test_a_second_signal_exits_at_once_and_corrupts_nothing(straight, tmp_path):
  """SIGINT, then SIGTERM once the first is taken: the second ends the process at once (the
  default action), inside a step that waits 120 s; whatever it cut short, every rerun finishes
  with the uninterrupted run's state."""
  workdir = tmp_path / "run"
  p = worker(workdir, "--pause-at", "2", "--pause", "120")
  read_until(p, "BATCH 2")
  p.send_signal(signal.SIGINT)
  read_until(p, "SIGINT: stopping after this step")
  p.send_signal(signal.SIGTERM)
  out, _ = p.communicate(timeout=100)  # well inside the step's 120 s wait
  assert p.returncode == -signal.SIGTERM, out[-3000:]
  assert "stopped by" not in out and "FINISHED" not in out
  reached, saved = last_logged(workdir), newest(workdir)
  assert same(run(tiny_cfg(workdir)), straight[1])
  assert logged_steps(workdir) == [1, 2, 3, 4]
  fault, test = "SIGINT, then SIGTERM (second signal)", "test_a_second_signal_exits_at_once"
  record(fault, test + "_and_corrupts_nothing", reached, saved, 2, workdir)


def test_nan_loss_never_saved(tmp_path):
  """A NaN at step 3 between log lines (log_every 100): it is caught at the step-4 save, before
  anything is written, and named; the newest checkpoint is step 2, with finite weights."""
  from controlvla_jax.training import checkpoints

  cfg = tiny_cfg(tmp_path, "train.log_every=100")
  asked = []
  counted = lambda start: (asked.append(b) or b for b in batches_of(cfg, nan_at=2)(start))
  with pytest.raises(metrics_lib.NonFiniteLossError, match="not finite at step 3;"):
    run(cfg, batches=counted)
  assert steps(tmp_path) == [2]
  _, model, _, step = checkpoints.load_policy(tmp_path)
  assert step == 2
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(nnx_state(model)))
  record("NaN loss at step 3 (stop)", "test_nan_loss_never_saved", len(asked), 2, 2, tmp_path)


def test_a_non_finite_step_is_skipped_and_counted(straight, tmp_path):
  """train.on_non_finite=skip: the bad step changes no weight, the run finishes, the count is
  in metrics.jsonl, and every checkpoint is finite."""
  cfg = tiny_cfg(tmp_path, "train.on_non_finite=skip")
  final = run(cfg, batches=batches_of(cfg, nan_at=2))
  rows = metrics_lib.read_rows(tmp_path / "metrics.jsonl")
  assert [r["skipped_steps"] for r in rows] == [0, 0, 1, 1]
  assert [r["non_finite"] for r in rows] == [0.0, 0.0, 1.0, 0.0]
  assert int(final.step) == 4 and steps(tmp_path) == [2, 4]
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(final))
  fault, test = "NaN loss at step 3 (skip)", "test_a_non_finite_step_is_skipped_and_counted"
  record(fault, test, rows[-1]["skipped_steps"], 0, 1, tmp_path)  # the updates dropped


def nnx_state(model):
  from flax import nnx

  return nnx.state(model, nnx.Param)


def full_disk(path) -> OSError:
  return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def test_enospc_during_checkpoint(straight, tmp_path, monkeypatch):
  """The disk fills while step 6 is saved (orbax's metadata write, in its save thread): one line,
  checkpoints/ byte for byte as before that save; the rerun with space finishes."""
  from etils.epath import gpath

  cfg, workdir = clone(straight, tmp_path / "run"), tmp_path / "run"
  cfg = tiny_cfg(workdir, "train.steps=6")
  before = tree(workdir / "checkpoints")
  real = gpath.PosixGPath.write_text

  def write_text(self, *a, **k):
    if self.name == "_METADATA" and "6.orbax-checkpoint-tmp" in str(self):
      raise full_disk(self)
    return real(self, *a, **k)

  monkeypatch.setattr(gpath.PosixGPath, "write_text", write_text)
  with pytest.raises(UserError) as e:
    run(cfg)
  assert "No space left on device" in e.value.message and "newest step: 4" in e.value.message
  assert "\n" not in str(e.value)
  assert tree(workdir / "checkpoints") == before
  reached, saved = last_logged(workdir), newest(workdir)
  monkeypatch.undo()
  assert int(run(cfg).step) == 6 and steps(workdir) == [2, 4, 6]
  assert logged_steps(workdir) == [1, 2, 3, 4, 5, 6]
  record("ENOSPC saving checkpoint 6", "test_enospc_during_checkpoint", reached, saved, 2, workdir)


def test_enospc_during_a_metrics_append(tmp_path, monkeypatch):
  """Half a record written, then a full disk: metrics.jsonl is cut back to what it was."""
  path = tmp_path / "metrics.jsonl"
  path.write_text('{"step": 1, "loss": 1.0}\n')
  before, real = path.read_bytes(), pathlib.Path.open

  class Full:
    def __init__(self, f):
      self.f = f

    def __enter__(self):
      return self

    def __exit__(self, *exc):
      self.f.close()

    def write(self, s):
      self.f.write(s[: len(s) // 2])
      self.f.flush()
      raise full_disk(path)

  def opened(self, mode="r", *a, **k):
    f = real(self, mode, *a, **k)
    return Full(f) if self == path and "a" in mode else f

  monkeypatch.setattr(pathlib.Path, "open", opened)
  writer = metrics_lib.MetricsWriter(tmp_path, tensorboard=False)
  with pytest.raises(UserError, match=r"could not append to .*No space left on device.* before"):
    writer.write(2, {"loss": 0.5})
  assert path.read_bytes() == before


def test_all_checkpoints_broken_one_line(straight, tmp_path, capsys):
  """Every step of a run damaged: `serve --checkpoint` and a fine-tune from it stop with one line
  naming the directory and the newest step's error; nothing is written anywhere."""
  from controlvla_jax.training import checkpoints

  pre = tmp_path / "pre"
  clone(straight, pre)
  for step in steps(pre):
    files = [p for p in (pre / "checkpoints" / str(step) / "policy").rglob("*") if p.is_file()]
    victim = max(files, key=lambda p: p.stat().st_size)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
  before = tree(pre)
  capsys.readouterr()
  assert cli.main(["serve", "--checkpoint", str(pre), "--port", "0"]) == 2
  err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
  assert len(err) == 1 and f"no checkpoint in {(pre / 'checkpoints').resolve()} restores" in err[0]
  assert "(2 tried; newest step 4: " in err[0], err

  ft = tmp_path / "ft"
  cfg = config_lib.get("tiny_finetune", [*SETS, f"train.workdir={ft}"])
  with pytest.raises(checkpoints.NoCheckpointError) as e:
    trainer.train(
      cfg,
      "finetune",
      pretrained=str(pre),
      batches=batches_of(cfg),
      stats=identity_norm_stats(cfg.model),
      progress=False,
    )
  assert "\n" not in str(e.value) and "newest step 4" in e.value.message
  assert not ft.exists() and tree(pre) == before


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def pair(workdir: pathlib.Path, *args: str, one: tuple[str, ...] = ()) -> list[subprocess.Popen]:
  """Both processes of a 2-process run (`one`: process 1's extra arguments). The peer watch
  waits 120 s unless `args` says otherwise: on a loaded machine one process's save or compile
  can keep it from answering for more than the 10 s that test_lost_peer_exits measures."""
  common = ["--steps", "6", "--processes", "2", "--port", str(free_port()), "--peer-timeout", "120"]
  common += args
  return [
    worker(workdir, *common, "--process-id", "0"),
    worker(workdir, *common, "--process-id", "1", *one),
  ]


@pytest.mark.slow
def test_two_processes_agree_on_the_preemption_step(tmp_path):
  """SIGTERM to process 1 only, inside step 3: both save step 3 (JAX's preemption sync point)
  and exit 0; process 0 says so in one line."""
  workdir = tmp_path / "run"
  p0, p1 = pair(workdir, "--pause-at", "2", "--pause", "5")
  read_until(p1, "BATCH 2")
  p1.send_signal(signal.SIGTERM)
  outs = [p.communicate(timeout=900)[0] for p in (p0, p1)]
  assert [p.returncode for p in (p0, p1)] == [0, 0], outs[0][-3000:] + outs[1][-3000:]
  assert [line for line in outs[0].splitlines() if line.startswith("stopped by")] == [
    f"stopped by SIGTERM after step 3: checkpoint 3 saved in {(workdir / 'checkpoints').resolve()}; "
    "rerun the same command to resume"
  ]
  assert steps(workdir) == [2, 3]
  fault, test = "SIGTERM to 1 of 2 processes", "test_two_processes_agree_on_the_preemption_step"
  record(fault, test, last_logged(workdir), newest(workdir), 0, workdir)


def first_batch(out: str) -> str:
  return next(line for line in out.splitlines() if line.startswith("BATCH "))


@pytest.mark.slow
def test_lost_peer_exits(tmp_path):
  """Process 1 is killed (SIGKILL) asking for step 3's batch: process 0 exits with status 1
  within its peer watch's bound (train.peer_timeout_s, 10 s here, and a quarter of it between
  barriers; JAX's own abort would come at 30 s), with one line naming process 1, no traceback and
  no abort. Both restarted resume from the last common checkpoint (step 2, or none where the kill
  cut the step-2 save short: the save's barrier needs both), each process's data stream where
  that checkpoint left it (fault_worker.py: process k's positions start at 1000 k), and finish."""
  workdir = tmp_path / "run"
  p0, p1 = pair(workdir, "--peer-timeout", "10", one=("--die-at", "3"))
  assert p1.wait(timeout=900) == -signal.SIGKILL
  died = time.monotonic()
  out0, _ = p0.communicate(timeout=180)
  took = time.monotonic() - died
  assert p0.returncode == peers.LOST_STATUS, out0[-3000:]
  lost = [line for line in out0.splitlines() if line.startswith("lost peer:")]
  assert len(lost) == 1 and lost[0].startswith(
    "lost peer: process 1 of 2 did not answer within 10 s (killed, crashed or hung)"
  ), out0[-3000:]
  assert not [w for w in ("Traceback", "Check failure", "Terminating", "FINISHED") if w in out0]
  assert took < 12.5 + 30, took  # the bound, and a margin for a loaded machine
  common, reached = steps(workdir), last_logged(workdir)
  assert common in ([], [2])
  q = pair(workdir)
  outs = [p.communicate(timeout=900)[0] for p in q]
  assert [p.returncode for p in q] == [0, 0], outs[0][-3000:]
  at = common[-1] if common else 0
  assert [first_batch(out) for out in outs] == [f"BATCH {at} at {at}", f"BATCH {at} at {1000 + at}"]
  assert (f"resumed from step {at}" in outs[0]) if common else "resumed" not in outs[0]
  assert "FINISHED" in outs[0] and logged_steps(workdir) == [1, 2, 3, 4, 5, 6]
  record("peer SIGKILLed (2 processes)", "test_lost_peer_exits", reached, at, 4, workdir)
