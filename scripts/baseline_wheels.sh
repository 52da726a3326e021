#!/usr/bin/env bash
# Build the wheels the GPU machine needs for the VMAS baseline into .wheels-baselines/ (git-ignored).
# The GPU image has torch 2.11, numpy, cloudpickle and jax but no network: vmas (an sdist on PyPI,
# built here into a wheel) and its import-time needs the image lacks travel as wheels. crazyflow
# does not: casadi alone is a 93 MB wheel, over the 64 MiB the device tool carries.
# On the GPU machine (carry .wheels-baselines and .wheels):
#   python3 -m pip install -q --no-index --no-deps --target /tmp/site .wheels-baselines/*.whl && export PYTHONPATH=/tmp/site:$PWD/src
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || PY="$(command -v python3.12 || command -v python3)"
OUT="$ROOT/.wheels-baselines"
rm -rf "$OUT"; mkdir -p "$OUT"
# Versions as in requirements-baselines.lock. --no-deps: the image provides torch and numpy.
"$PY" -m pip wheel --quiet --no-deps --no-binary vmas,gym --wheel-dir "$OUT" \
  vmas==1.5.2 gym==0.26.2 gym-notices==0.0.8 pyglet==1.5.27 six==1.17.0
ls -l "$OUT"
total=$(du -cb "$OUT"/*.whl | tail -1 | cut -f1)
echo "total $total bytes"
# The carry limit is 64 MiB for the whole tree; keep these well under it (15 MiB).
[ "$total" -lt $((15 * 1024 * 1024)) ] || { echo "error: .wheels-baselines is over 15 MiB" >&2; exit 1; }
