# Sourced by scripts/train and scripts/test: find Python >= 3.12, then create or refresh .venv
# from requirements.lock when it is missing or the pins changed. Never edit .venv by hand.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"

find_python() {
  local cand
  for cand in python3.14 python3.13 python3.12 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then
      command -v "$cand"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    local root; root="$(pyenv root)"
    for cand in "$root"/versions/3.1[2-9]*/bin/python3; do
      if [ -x "$cand" ] && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then
        echo "$cand"; return 0
      fi
    done
  fi
  return 1
}

pins_stamp() {
  cat "$ROOT/requirements.lock" "$ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1
}

ensure_venv() {
  local want; want="$(pins_stamp)"
  if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.pins" 2>/dev/null)" = "$want" ]; then
    return 0
  fi
  local py
  if ! py="$(find_python)"; then
    echo "error: defoneos-mava needs Python >= 3.12 (jax 0.11 requires it)." >&2
    echo "       None was found on PATH or under pyenv. Install one (e.g. 'pyenv install 3.12') and rerun." >&2
    exit 2
  fi
  local log="$ROOT/.venv-setup.log"
  echo "[setup] building .venv with $("$py" --version) from requirements.lock (log: $log) ..." >&2
  rm -rf "$VENV"
  if ! {
    "$py" -m venv "$VENV" &&
      "$VENV/bin/python" -m pip install --disable-pip-version-check --upgrade pip &&
      "$VENV/bin/python" -m pip install --disable-pip-version-check -r "$ROOT/requirements.lock" &&
      "$VENV/bin/python" -m pip install --disable-pip-version-check --no-deps -e "$ROOT"
  } >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    echo "error: could not build .venv from requirements.lock (full log: $log)." >&2
    echo "       Check the network to the package index and rerun; .venv was removed." >&2
    rm -rf "$VENV"
    exit 2
  fi
  echo "$want" > "$VENV/.pins"
  echo "[setup] .venv ready" >&2
}
