#!/usr/bin/env bash
# The project as a user installs it from a wheel, not from a checkout: builds the wheels of the
# project and of packages/controlvla-client (from a copy of the working tree, so the checkout gets
# no build/), installs them (not editable) into a fresh venv, and runs
# `controlvla info --config tiny_finetune` (an experiment file of configs/, which must come from
# inside the installed package) from an empty folder, then the same config given as a file path.
#
#   bash scripts/wheel_check.sh          # the wheels --no-deps, plus what `info` imports
#   FULL=1 bash scripts/wheel_check.sh   # the wheels with every declared dependency (minutes)
#
# Prints where controlvla_jax and its configs were imported from, then the `info` output; exits
# non-zero if either lies in the checkout or if `info` fails.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PYTHON:-python3}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

mkdir "$WORK/src" "$WORK/dist" "$WORK/elsewhere"
git ls-files -z --cached --others --exclude-standard | tar --null -T - -cf - | tar -C "$WORK/src" -xf -
"$ROOT/.venv/bin/python" -m pip wheel -q --no-deps --disable-pip-version-check -w "$WORK/dist" \
  "$WORK/src" "$WORK/src/packages/controlvla-client"
ls "$WORK/dist"

"$PY" -m venv "$WORK/venv"
PIP=("$WORK/venv/bin/python" -m pip install -q --disable-pip-version-check)
if [ "${FULL:-0}" = 1 ]; then
  "${PIP[@]}" "$WORK"/dist/*.whl
else
  "${PIP[@]}" --no-deps "$WORK"/dist/*.whl
  # What `controlvla info` imports (the model and config code; no TensorFlow, no data pipeline);
  # pip's resolver then lists the declared dependencies left out, which is expected here.
  "${PIP[@]}" jax flax jaxtyping optax numpy msgpack websockets
fi

cd "$WORK/elsewhere"
env -u PYTHONPATH JAX_PLATFORMS=cpu "$WORK/venv/bin/python" -c '
import pathlib, sys
import controlvla_jax
from controlvla_jax import config
pkg = pathlib.Path(controlvla_jax.__file__).resolve().parent
print("controlvla_jax from", pkg, "; configs from", config.CONFIG_DIR)
root = pathlib.Path(sys.argv[1]).resolve()
assert not pkg.is_relative_to(root) and config.CONFIG_DIR.is_relative_to(pkg), "not the wheel"
' "$ROOT"
env -u PYTHONPATH JAX_PLATFORMS=cpu "$WORK/venv/bin/controlvla" info --config tiny_finetune
# A config given as a file path instead of a name.
cp "$ROOT/configs/tiny_finetune.py" my_experiment.py
env -u PYTHONPATH JAX_PLATFORMS=cpu "$WORK/venv/bin/controlvla" info --config ./my_experiment.py \
  | grep -F "experiment './my_experiment.py'"
