"""Latency of one client against the policy server, and where the time goes.

  python benchmarks/serve_latency.py                         # tiny and paper, random weights
  python benchmarks/serve_latency.py --configs tiny --requests 200 --camera 480x640

For each config it starts `controlvla serve --config NAME --random-init` in a subprocess and sends
requests one at a time. Columns (medians, ms): round trip seen by the client; infer (the jitted
call); server (decode -> reply, so server - infer is validation, resizing and thread hand-offs);
serialization (msgpack pack + unpack of request and reply, both ends, timed here on the same
messages) and its share of the round trip.
"""

from __future__ import annotations

import argparse
import sys

from controlvla_jax.bench.serving import measure


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--configs", nargs="+", default=["tiny", "paper"])
  parser.add_argument("--requests", type=int, default=50)
  parser.add_argument("--camera", help="HxW of the frames sent, e.g. 480x640; default: the model's")
  parser.add_argument("--object-branch", action="store_true")
  args = parser.parse_args()
  camera = tuple(int(v) for v in args.camera.split("x")) if args.camera else None
  results = [measure(c, args.requests, camera, args.object_branch) for c in args.configs]
  print(
    f"{'config':<14}{'image':>9}{'request':>10}{'round trip':>13}{'infer':>12}{'server':>12}"
    f"{'serialize':>12}{'share':>8}"
  )
  for r in results:
    print(
      f"{r['config']:<14}{r['image']:>9}{r['request_kb']:>8.0f}KB{r['round_trip']:>11.2f}ms"
      f"{r['infer']:>10.2f}ms{r['server']:>10.2f}ms{r['serialization']:>10.3f}ms"
      f"{r['share']:>8.2%}"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
