#!/usr/bin/env bash
# The robot client as a robot computer installs it, end to end: a fresh venv with NumPy 1.x and no
# JAX, `pip install packages/controlvla-client` (from a copy, so pip leaves no build/ in the
# checkout), then one round trip (scripts/client_round_trip.py) against
# `controlvla serve --config tiny --random-init` on 127.0.0.1, run from the project's .venv.
#
#   bash scripts/client_fresh_venv.sh                 # numpy==1.26.4
#   NUMPY='numpy>=2' bash scripts/client_fresh_venv.sh
#
# Prints the client venv's versions, then the round trip's JSON line; exits non-zero if the
# install or the round trip fails, or if that venv can import JAX, TensorFlow or controlvla_jax.
# tests/client/test_fresh_venv.py makes the same check under pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PYTHON:-python3}
NUMPY=${NUMPY:-numpy==1.26.4}
WORK=$(mktemp -d)
SERVER=
cleanup() {
  [ -n "$SERVER" ] && kill "$SERVER" 2>/dev/null && wait "$SERVER" 2>/dev/null
  rm -rf "$WORK"
}
trap cleanup EXIT

# The server compiles while the venv is built.
JAX_PLATFORMS=cpu "$ROOT/.venv/bin/controlvla" serve --config tiny --random-init \
  --host 127.0.0.1 --port 0 >"$WORK/server.log" 2>&1 &
SERVER=$!

"$PY" -m venv "$WORK/venv"
PIP=("$WORK/venv/bin/python" -m pip install -q --disable-pip-version-check)
"${PIP[@]}" "$NUMPY"
mkdir "$WORK/src"
tar -C packages --exclude build --exclude '*.egg-info' --exclude .ruff_cache -cf - controlvla-client \
  | tar -C "$WORK/src" -xf -
"${PIP[@]}" "$WORK/src/controlvla-client"
"$WORK/venv/bin/python" -m pip list --disable-pip-version-check --format freeze

URL=
for _ in $(seq 600); do
  URL=$(sed -nE 's/^serving \S+ on (ws:\S+)$/\1/p' "$WORK/server.log")
  [ -n "$URL" ] && break
  kill -0 "$SERVER" 2>/dev/null || { cat "$WORK/server.log" >&2; echo "the server exited" >&2; exit 1; }
  sleep 1
done
[ -n "$URL" ] || { cat "$WORK/server.log" >&2; echo "the server did not start" >&2; exit 1; }

# From the temporary folder and without PYTHONPATH, so nothing of the checkout is importable.
OUT=$(cd "$WORK" && env -u PYTHONPATH "$WORK/venv/bin/python" "$ROOT/scripts/client_round_trip.py" "$URL")
echo "$OUT"
echo "$OUT" | "$WORK/venv/bin/python" -c '
import json, sys
got = json.load(sys.stdin)
assert got["found"] == [], "the client venv can import %s" % got["found"]
assert got["health"] and got["same_first_chunk"], got
print("ok: numpy", got["numpy"], "actions", got["actions"], "without", "jax, tensorflow, controlvla_jax")'
