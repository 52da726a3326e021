#!/usr/bin/env bash
# Fetch into .wheels-gpu/ (git-ignored) the wheels that scripts/gpu_session.sh installs on the GPU
# machine, at the versions requirements.lock pins. The GPU image already holds jax, jaxlib, numpy,
# ml_dtypes, scipy, onnx and onnxruntime and has no network; everything else the trainer and the
# benchmarks import travels as wheels. MJX=1 adds mujoco and mujoco-mjx (37 MB) for the physics
# benchmark's MJX backend; without them the whole set is about 43 MB, under the 64 MiB a device
# call carries together with the working tree.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
OUT="$ROOT/.wheels-gpu"
names=(PyYAML pydantic pydantic_core annotated-types typing-inspection typing_extensions rich markdown-it-py
  mdurl Pygments gymnasium Farama-Notifications cloudpickle pettingzoo dm-env absl-py optax etils tensorboardX
  protobuf matplotlib contourpy cycler fonttools kiwisolver pyparsing python-dateutil six pillow packaging
  cryptography cffi pycparser mcap lz4 zstandard mcap-protobuf-support foxglove-schemas-protobuf filelock opt_einsum)
[ "${MJX:-0}" = 1 ] && names+=(mujoco mujoco-mjx glfw PyOpenGL trimesh)
pins=()
for name in "${names[@]}"; do
  pin="$(grep -i -E "^${name}==" "$ROOT/requirements.lock")" || { echo "error: $name is not pinned in requirements.lock" >&2; exit 1; }
  pins+=("$pin")
done
rm -rf "$OUT"; mkdir -p "$OUT"
platforms=()
for p in manylinux_2_34 manylinux_2_28 manylinux_2_27 manylinux_2_24 manylinux_2_17 manylinux2014 manylinux1; do
  platforms+=(--platform "${p}_x86_64")
done
python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  "${platforms[@]}" -d "$OUT" "${pins[@]}"
total=$(du -cb "$OUT"/*.whl | tail -1 | cut -f1)
echo "$(ls "$OUT" | wc -l) wheels, $total bytes in $OUT"
[ "$total" -lt $((56 * 1024 * 1024)) ] || { echo "error: .wheels-gpu is over 56 MiB; the device call carries 64 MiB in all" >&2; exit 1; }
