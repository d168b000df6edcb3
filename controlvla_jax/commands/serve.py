"""`controlvla serve`: compile a policy, then answer robot clients over WebSocket.

  controlvla serve --checkpoint runs/pick_cube [--host 127.0.0.1] [--port 8000]
  controlvla serve --config tiny --random-init [--object-branch] [--head flow]   # no checkpoint
  controlvla serve --config paper --random-init   # relative proprio (--proprio), as released

The port opens only after the policy is compiled and warmed up, so a 200 from GET /healthz means
ready. SIGTERM or Ctrl-C closes every connection and exits 0. Set CONTROLVLA_SERVE_TOKEN (or pass
--token) to require "Authorization: Bearer <token>" on the handshake.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import logging
import os
import pathlib
import signal
import socket

from controlvla_jax.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from controlvla_jax.models.config import VARIANTS

  source = parser.add_mutually_exclusive_group(required=True)
  source.add_argument("--checkpoint", help="training output to serve (config, weights, norm stats)")
  source.add_argument("--config", choices=sorted(VARIANTS), help="model config, with --random-init")
  parser.add_argument(
    "--random-init",
    action="store_true",
    help="random weights, identity normalization, a hash text embedding",
  )
  parser.add_argument(
    "--object-branch", action="store_true", help="with --config: add the object branch"
  )
  parser.add_argument(
    "--head",
    choices=["diffusion", "flow"],
    default=None,
    help="with --config: the action head (model.head; default: the config's)",
  )
  parser.add_argument(
    "--proprio",
    choices=["absolute", "relative"],
    default=None,
    help="with --config: the proprio the model reads (data.proprio; default: the config's, "
    "relative for paper); relative requests carry proprio_start",
  )
  parser.add_argument("--seed", type=int, default=0, help="init seed of --random-init")
  parser.add_argument(
    "--compute-dtype",
    choices=["float32", "bfloat16"],
    default=None,
    help="serve in this compute dtype (default: the one the policy trained in; "
    "the metadata says which)",
  )
  parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default: loopback)")
  parser.add_argument(
    "--port", type=int, default=8000, help="0 picks a free port; checked before the policy compiles"
  )
  parser.add_argument(
    "--token",
    default=os.environ.get("CONTROLVLA_SERVE_TOKEN"),
    help="shared token clients must send (default: $CONTROLVLA_SERVE_TOKEN)",
  )
  parser.add_argument("--max-message-mb", type=float, default=32.0, help="largest request served")
  parser.add_argument("--request-timeout", type=float, default=30.0, help="seconds per request")
  parser.add_argument(
    "--batch-sizes",
    type=_batch_sizes,
    default="1",
    metavar="N,N,...",
    help="batch sizes compiled at warm-up: requests queued together (from any "
    "robots) share one call, padded to the next size; e.g. 1,2,4,8 for "
    "several robots",
  )
  from controlvla_jax.objects import tracker

  tracker.add_arguments(parser)  # --segmenter-provider, --detector, --segmenter, --box-threshold


def _batch_sizes(text: str) -> tuple[int, ...]:
  try:
    sizes = tuple(int(n) for n in text.split(","))
  except ValueError:
    sizes = ()
  if not sizes or min(sizes) < 1:
    raise argparse.ArgumentTypeError(f"expected positive ints separated by commas, got {text!r}")
  return sizes


def _load(args: argparse.Namespace):
  """-> (ServingPolicy, the instruction to warm up with), from a run or from a named config."""
  import jax

  from controlvla_jax.config import DataConfig
  from controlvla_jax.models import policy as policy_lib
  from controlvla_jax.models.config import VARIANTS
  from controlvla_jax.serving import policy

  if args.checkpoint:
    return policy.from_run(args.checkpoint, args.compute_dtype, args.batch_sizes)
  cfg = VARIANTS[args.config]()
  if args.head:
    cfg = cfg.replace(head=args.head)
  if args.object_branch:
    cfg = cfg.with_object_branch()
  proprio, cfg = _with_proprio(cfg, args.proprio)
  model = policy_lib.create(cfg, jax.random.key(args.seed))
  return policy.ServingPolicy(
    cfg,
    model,
    policy.identity_norm_stats(cfg),
    policy.hash_embedder(cfg.text_dim),
    crop_scale=DataConfig().crop_scale,
    proprio=proprio,
    compute_dtype=args.compute_dtype,
    batch_sizes=args.batch_sizes,
  ), ""


def _with_proprio(cfg, proprio: str | None):
  """(the proprio representation, the config that reads it) of a --config policy: `proprio`, or
  the config's own: relative where its proprio keys are the released ones (the paper's), so the
  server turns the robot's absolute poses and `proprio_start` into what the model reads."""
  from controlvla_jax.data import actions

  space = {d: name for name, d in actions.SPACES.items()}[cfg.action_dim]
  if proprio is None:
    proprio = "relative" if cfg.proprio_keys == actions.PROPRIO["relative"] else "absolute"
  try:
    keys = actions.proprio_keys(proprio, space)
  except ValueError as e:
    raise UserError(f"--proprio {proprio} with --config {cfg.name}: {e}") from None
  relative = proprio == "relative"
  return proprio, cfg.replace(proprio_dim=sum(keys), proprio_keys=keys if relative else ())


def _is_loopback(host: str) -> bool:
  try:
    return all(
      ipaddress.ip_address(info[4][0]).is_loopback for info in socket.getaddrinfo(host, None)
    )
  except (OSError, ValueError):
    return False


async def _serve_until_signal(server, host: str, name: str) -> None:
  stop = asyncio.Event()
  loop = asyncio.get_running_loop()
  for sig in (signal.SIGTERM, signal.SIGINT):
    loop.add_signal_handler(sig, stop.set)
  on_ready = lambda port: print(f"serving {name} on ws://{host}:{port}/", flush=True)
  await server.serve(stop, on_ready=on_ready)
  print("server stopped", flush=True)


def check_port_free(host: str, port: int) -> None:
  """Raises a UserError when `host:port` cannot be bound (checked before the slow compile)."""
  if port == 0:
    return
  try:
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
  except OSError as e:
    raise UserError(f"--host {host} does not resolve ({e.strerror})") from None
  family, _, _, _, address = infos[0]
  with socket.socket(family, socket.SOCK_STREAM) as s:
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server does
    try:
      s.bind(address)
    except OSError as e:
      raise UserError(
        f"cannot listen on {host}:{port}: {e.strerror}",
        "stop what holds that port, or pick another --port (0 picks a free one)",
      ) from None


def check_sources(args: argparse.Namespace) -> None:
  if args.config and not args.random_init:
    raise UserError("--config serves random weights: add --random-init, or pass --checkpoint")
  if args.checkpoint and (args.random_init or args.object_branch or args.proprio):
    raise UserError(
      "--random-init, --object-branch and --proprio go with --config, not --checkpoint",
      "a run serves the proprio it trained with",
    )
  if args.checkpoint:
    from controlvla_jax.commands.train import check_run_json
    from controlvla_jax.training import rundir

    check_run_json(args.checkpoint, "--checkpoint")
    rundir.read_config(args.checkpoint, "--checkpoint")  # a run directory, or one line now
    if not any(p.name.isdigit() for p in (pathlib.Path(args.checkpoint) / "checkpoints").glob("*")):
      raise UserError(
        f"{args.checkpoint} holds no checkpoint yet",
        "train it first, or wait for its first checkpoint (train.checkpoint_every)",
      )


def run(args: argparse.Namespace) -> int:
  check_sources(args)
  check_port_free(args.host, args.port)
  logging.getLogger("websockets.server").setLevel(logging.INFO)
  from controlvla_jax.objects import tracker
  from controlvla_jax.serving.server import PolicyServer, ServerConfig

  make_tracker = tracker.from_args(
    args
  )  # None without --segmenter-provider; fails fast on bad flags
  policy, task = _load(args)
  print(f"compiled and warmed up in {policy.warmup(task):.1f} s", flush=True)
  if args.token is None and not _is_loopback(args.host):
    logging.warning(
      "serving on %s without a token: anyone who can reach it can drive the robot", args.host
    )
  config = ServerConfig(
    host=args.host,
    port=args.port,
    token=args.token,
    max_message_bytes=int(args.max_message_mb * 2**20),
    request_timeout_s=args.request_timeout,
  )
  name = policy.metadata["model"]
  asyncio.run(_serve_until_signal(PolicyServer(policy, config, make_tracker), args.host, name))
  return 0
