#!/usr/bin/env bash
# Runs every test of the project:
#   1. the Rust workspace: cargo test --workspace --release (the numeric tests are slow unoptimised);
#   2. the Python package: scripts/test_python.sh builds the extension with maturin into a fresh
#      virtualenv (.venv-py) and runs crates/pcam-py/tests;
#   3. the torch side: training/tests in a virtualenv (.venv-train) with torch, numpy, safetensors.
# The torch install (large) runs in the background while the Rust tests build.
# Usage: bash scripts/test.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"
BASE_PY="${PYTHON:-python3}"

TRAIN_VENV="${PCAM_TRAIN_VENV:-$ROOT/.venv-train}"
TRAIN_LOG="$(mktemp)"
(
    set -e
    if [ ! -x "$TRAIN_VENV/bin/python" ]; then
        "$BASE_PY" -m venv "$TRAIN_VENV"
    fi
    "$TRAIN_VENV/bin/python" -m pip install --quiet --upgrade pip
    "$TRAIN_VENV/bin/python" -m pip install --quiet -r training/requirements.txt pytest
) >"$TRAIN_LOG" 2>&1 &
TRAIN_SETUP=$!

echo "== cargo test --workspace --release =="
cargo test --workspace --release

echo "== python package (maturin + pytest) =="
bash scripts/test_python.sh

echo "== torch twin and training (pytest) =="
if ! wait "$TRAIN_SETUP"; then
    cat "$TRAIN_LOG" >&2
    echo "error: could not install the training requirements" >&2
    exit 1
fi
rm -f "$TRAIN_LOG"
(cd training && "$TRAIN_VENV/bin/python" -m pytest -q tests)
echo "== all tests passed =="
