"""The `controlvla` command.

Each subcommand lives in its own module exposing `add_arguments(parser)` and `run(args)`; the
module is imported only when its subcommand runs, so `controlvla --help` and the light commands
start without importing JAX or TensorFlow.

A mistake in what the user gave (a `UserError`, a bad value, a missing file) prints one line, the
message and a hint, and exits 2; `--debug` shows the traceback instead. Library chatter (orbax,
TensorFlow, absl) stays off unless `--verbose`.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
import traceback

# name -> (module, one-line help). Keep in alphabetical order.
COMMANDS: dict[str, tuple[str, str]] = {
  "bench": (
    "controlvla_jax.commands.bench",
    "time training, sampling, data and serving; print the table",
  ),
  "collect": (
    "controlvla_jax.commands.collect",
    "scripted-expert Meta-World demos as a DROID-schema dataset",
  ),
  "convert": (
    "controlvla_jax.commands.convert",
    "LeRobot v3, robomimic HDF5 or per-episode npz demos as a DROID-schema dataset",
  ),
  "convert-weights": (
    "controlvla_jax.commands.convert_weights",
    "convert CLIP ViT weights into our format",
  ),
  "demo": (
    "controlvla_jax.commands.demo",
    "the built-in end-to-end run: collect, pre-train, fine-tune, serve, evaluate",
  ),
  "embed-text": (
    "controlvla_jax.commands.embed_text",
    "embed an instruction with the frozen text encoder",
  ),
  "eval": (
    "controlvla_jax.commands.eval",
    "closed-loop Meta-World evaluation through the policy server",
  ),
  "finetune": (
    "controlvla_jax.commands.finetune",
    "few-shot fine-tune a pre-trained policy with the object branch",
  ),
  "import-released": (
    "controlvla_jax.commands.import_released",
    "a run from the authors' released checkpoint",
  ),
  "info": ("controlvla_jax.commands.info", "print a config's parameter counts and shapes"),
  "masks": (
    "controlvla_jax.commands.masks",
    "add object masks to a dataset (GroundingDINO+SAM2 or mask files)",
  ),
  "overlay": (
    "controlvla_jax.commands.overlay",
    "draw a dataset episode's object masks over its frames",
  ),
  "pretrain": ("controlvla_jax.commands.pretrain", "pre-train (or resume) a policy on RLDS data"),
  "serve": ("controlvla_jax.commands.serve", "serve a policy to robot clients over WebSocket"),
  "stats": ("controlvla_jax.commands.stats", "compute a dataset's normalization statistics (JSON)"),
  "study": (
    "controlvla_jax.commands.study",
    "the simulation comparison and ablations (RESULTS.md)",
  ),
  "sweep": (
    "controlvla_jax.commands.sweep",
    "one-factor arms of a from-scratch policy on one task, evaluated",
  ),
}
GLOBAL_FLAGS = ("--debug", "--verbose")
# TensorFlow re-raises an error of a tf.data function as its own type, the Python one in the text.
WRAPPED = re.compile(r"^\s*(?:ValueError|FileNotFoundError|UserError): (.+)$", re.M)
# Errors that are about the user's input, not a bug: one line, no traceback.
USER_ERRORS = (
  ValueError,
  FileNotFoundError,
  FileExistsError,
  NotADirectoryError,
  PermissionError,
  ModuleNotFoundError,
)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
  """Keeps the docstring layout of descriptions and epilogs, and shows every option's default."""

  def _get_help_string(self, action):
    text = action.help or ""
    if "default" in text or not _shows_default(action):
      return text
    return f"{text} (default: %(default)s)" if text else "default: %(default)s"


def _shows_default(action: argparse.Action) -> bool:
  d = action.default
  return bool(action.option_strings) and not (
    d is None or d is False or d is argparse.SUPPRESS or d == [] or d == ""
  )


def _top_level_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="controlvla",
    description="ControlVLA in JAX: pre-train, fine-tune, serve, evaluate.",
    epilog="every command also takes --debug (tracebacks) and --verbose (library logs)",
  )
  sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
  for name, (_, help_text) in sorted(COMMANDS.items()):
    sub.add_parser(name, help=help_text, add_help=False)
  return parser


def _is_bug(e: BaseException) -> bool:
  """One of our own modules failing to import is a broken install, not a user's mistake."""
  return isinstance(e, ModuleNotFoundError) and (e.name or "").startswith("controlvla")


def _one_line(e: BaseException) -> str:
  if isinstance(e, ModuleNotFoundError):
    return (
      f"missing Python package {e.name!r}; install it (see pyproject.toml's extras: "
      "pip install 'controlvla-jax[sim]' or '[segment]')"
    )
  text = " ".join(str(getattr(e, "message", e)).split()) or type(e).__name__
  if not hasattr(e, "hint"):  # not one of ours: the traceback may be wanted
    return f"{text} (--debug shows where)"
  return f"{text} (hint: {e.hint})" if e.hint else text


def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  flags = {a for a in argv if a in GLOBAL_FLAGS}
  argv = [a for a in argv if a not in GLOBAL_FLAGS]
  if not argv or argv[0] not in COMMANDS:
    _top_level_parser().parse_args(argv)  # prints the command list, or argparse's error
    return 2
  from controlvla_jax.commands import output

  output.configure("--verbose" in flags)
  module_name, help_text = COMMANDS[argv[0]]
  module = importlib.import_module(module_name)
  parser = argparse.ArgumentParser(
    prog=f"controlvla {argv[0]}",
    description=(module.__doc__ or help_text).strip(),
    epilog=getattr(module, "EPILOG", None),
    formatter_class=HelpFormatter,
  )
  module.add_arguments(parser)
  for action in parser._actions:  # argparse prints no help line at all for help=None
    if action.help is None and _shows_default(action):
      action.help = "default: %(default)s"
  parser.add_argument("--debug", action="store_true", help="show the traceback of any error")
  parser.add_argument("--verbose", action="store_true", help="also the libraries' log lines")
  parser.set_defaults(debug="--debug" in flags, verbose="--verbose" in flags)
  args = parser.parse_args(argv[1:])
  try:
    return int(module.run(args) or 0)
  except KeyboardInterrupt:
    print(f"controlvla {argv[0]}: interrupted", file=sys.stderr)
    return 130
  except Exception as e:
    line = _user_error_line(e)
    if line is None:
      raise
    if "--debug" in flags:
      traceback.print_exc()
    else:
      print(f"controlvla {argv[0]}: error: {line}", file=sys.stderr)
    return 2


def _user_error_line(e: Exception) -> str | None:
  """The one line for a user's mistake, or None for a bug (which keeps its traceback)."""
  if isinstance(e, USER_ERRORS) and not _is_bug(e):
    return _one_line(e)
  if type(e).__module__.startswith("tensorflow"):  # raised inside a tf.data function
    found = WRAPPED.findall(str(e))
    if found:
      return f"{' '.join(found[-1].split())} (in the input pipeline; --debug shows where)"
  return None


if __name__ == "__main__":
  sys.exit(main())
