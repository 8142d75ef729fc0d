#!/usr/bin/env bash
# Runs every test of the project: the Rust workspace (release profile: the numeric tests are
# slow unoptimised) and the Python tests. Creates ./.venv with what the Python side needs when it
# is missing. Usage: bash scripts/test.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

VENV="${PCAM_VENV:-$ROOT/.venv}"
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install --quiet --upgrade pip >/dev/null
"$PY" -m pip install --quiet -r training/requirements.txt pytest

echo "== cargo test (workspace, release) =="
cargo test --workspace --release

echo "== pytest (training) =="
(cd training && "$PY" -m pytest -q tests)
