"""Test setup: CPU only, TensorFlow kept off any accelerator, JAX's compilation cache on disk."""

import os
import pathlib
import queue
import re
import resource
import signal
import subprocess
import sys
import threading

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")  # TensorFlow must not claim a GPU
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# Headless MuJoCo rendering, before any test module imports mujoco or metaworld.
os.environ.setdefault("MUJOCO_GL", "egl")
# XLA's backend optimizations off: most of a test's CPU time is compiling tiny programs, which at
# level 0 takes about half as long; a test compares results, never speed (the benchmarks under
# controlvla_jax/bench run with XLA's defaults). Test subprocesses that set XLA_FLAGS of their
# own start from CONTROLVLA_TEST_XLA_FLAGS.
os.environ["CONTROLVLA_TEST_XLA_FLAGS"] = "--xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = " ".join(
  filter(None, [os.environ.get("XLA_FLAGS", ""), os.environ["CONTROLVLA_TEST_XLA_FLAGS"]])
)

import jax  # noqa: E402
import pytest  # noqa: E402

_cache = (
  pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache"))
  / "controlvla_jax"
  / "jax"
)
jax.config.update("jax_compilation_cache_dir", str(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_xdist_auto_num_workers(config):
  """`-n auto`: a worker per core, at most 4 (each holds TensorFlow, JAX and MuJoCo, about 2 GB,
  and several tests start processes of their own)."""
  return max(1, min(len(os.sched_getaffinity(0)), 4))


def pytest_addoption(parser):
  parser.addoption(
    "--cpu-durations",
    type=int,
    default=0,
    metavar="N",
    help="list the N tests that used the most CPU time (this process and the processes it waited "
    "for): unlike wall time, it does not grow with the machine's load",
  )
  parser.addoption(
    "--cpu-log",
    default="",
    metavar="PATH",
    help="with --cpu-durations: also append each test's CPU seconds to PATH as it ends",
  )


_CPU: dict[str, float] = {}  # node id -> CPU seconds, on the controller
_CPU_START = pytest.StashKey[float]()
_OUTCOME: dict[str, str] = {}


def _cpu_seconds() -> float:
  own = resource.getrusage(resource.RUSAGE_SELF)
  children = resource.getrusage(resource.RUSAGE_CHILDREN)
  return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
  if item.config.getoption("--cpu-durations"):
    item.stash[_CPU_START] = _cpu_seconds()  # module fixtures count towards their first test


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
  report = yield
  if call.when == "teardown" and _CPU_START in item.stash:
    report.user_properties.append(("cpu_s", _cpu_seconds() - item.stash[_CPU_START]))
  return report


def pytest_runtest_logreport(report):
  if report.when == "teardown":
    for key, value in report.user_properties:
      if key == "cpu_s":
        _CPU[report.nodeid] = value
        if _CPU_LOG:
          with open(_CPU_LOG[0], "a") as f:
            f.write(f"{value:.1f} {report.nodeid} {_OUTCOME.pop(report.nodeid, 'passed')}\n")
  elif report.failed or report.skipped:
    _OUTCOME[report.nodeid] = report.outcome  # a failed setup or call, named on its line


_CPU_LOG: list[str] = []


def pytest_configure(config):
  if config.getoption("--cpu-log", ""):
    _CPU_LOG.append(config.getoption("--cpu-log"))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
  if not (n := config.getoption("--cpu-durations")) or not _CPU:
    return
  files: dict[str, float] = {}
  for nodeid, s in _CPU.items():
    files[nodeid.split("::")[0]] = files.get(nodeid.split("::")[0], 0.0) + s
  write = terminalreporter.write_line
  terminalreporter.section(f"CPU seconds: {sum(_CPU.values()):.0f} in all; the {n} largest")
  for nodeid, s in sorted(_CPU.items(), key=lambda kv: -kv[1])[:n]:
    write(f"{s:8.1f}  {nodeid}")
  terminalreporter.section("CPU seconds by file")
  for path, s in sorted(files.items(), key=lambda kv: -kv[1])[:n]:
    write(f"{s:8.1f}  {path}")


def pytest_collection_modifyitems(config, items):
  """The files that hold `slow` tests first (each keeps its order): on several workers the
  longest files start early instead of finishing alone at the end."""
  slow = {item.path for item in items if item.get_closest_marker("slow")}
  items.sort(key=lambda item: item.path not in slow)  # stable


@pytest.fixture(scope="session")
def fake_batches():
  """cfg -> the trainer's `batches(start)`: fake batches that depend only on the step, so a
  resumed run sees the batches an uninterrupted one does."""

  def make(cfg):
    def batches(start):
      step = start
      while True:
        yield cfg.model.fake_batch(cfg.data.batch_size, seed=step)
        step += 1

    return batches

  return make


class CliServer:
  """`controlvla serve <args> --port 0` in a subprocess, its output read line by line."""

  def __init__(self, *args: str):
    env = {
      **os.environ,
      "JAX_PLATFORMS": "cpu",
      "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir),
      "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
    }
    self.proc = subprocess.Popen(
      [sys.executable, "-m", "controlvla_jax.cli", "serve", *args, "--port", "0"],
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
      env=env,
    )
    self.seen: list[str] = []
    self._lines: queue.Queue[str | None] = queue.Queue()  # None once the output closes
    threading.Thread(target=self._forward, daemon=True).start()

  def _forward(self) -> None:
    for line in self.proc.stdout:
      self._lines.put(line)
    self._lines.put(None)

  def _next_line(self) -> str | None:
    # The timeout only guards against a hang; no test asserts anything about speed with it.
    line = self._lines.get(timeout=600)
    if line is not None:
      self.seen.append(line)
    return line

  def url(self) -> str:
    """Waits for the "serving <model> on ws://host:port/" line and returns the address."""
    while (line := self._next_line()) is not None:
      if m := re.match(r"serving \S+ on (ws://\S+)", line):
        return m.group(1)
    raise AssertionError(f"the server exited before serving:\n{self.output()}")

  def stop(self) -> int:
    """SIGTERM, then the exit code."""
    self.proc.send_signal(signal.SIGTERM)
    return self.proc.wait(timeout=120)

  def output(self) -> str:
    """Everything the server printed (all of it once the process has exited)."""
    if self.proc.poll() is not None:
      while self._next_line() is not None:
        pass
      self._lines.put(None)  # so a second call returns at once
    return "".join(self.seen)


@pytest.fixture
def cli_server():
  """Starts `CliServer`s; any still running at the end of the test is killed."""
  started: list[CliServer] = []

  def start(*args: str) -> CliServer:
    started.append(CliServer(*args))
    return started[-1]

  yield start
  for server in started:
    if server.proc.poll() is None:
      server.proc.kill()
      server.proc.wait()
