#!/usr/bin/env bash
# Runs every test of the project:
#   0. formatting (cargo fmt --check) and lints (clippy, warnings are errors);
#   1. the Rust workspace: cargo test --workspace --release (the numeric tests are slow unoptimised);
#   2. the Python package: scripts/test_python.sh builds the extension with maturin into a fresh
#      virtualenv (.venv-py) and runs crates/pcam-py/tests;
#   3. the torch side: training/tests in a virtualenv (.venv-train) with torch, numpy, safetensors,
#      onnx and onnxruntime (incl. the ONNX export checked by onnxruntime against torch);
#   4. the ONNX Runtime backend (feature onnx): the graphs exported in that venv, ORT_DYLIB_PATH
#      pointed at the onnxruntime wheel's library, then the ONNX tests of pcam-core, the
#      integration suite, the CLI and the Python bindings (an onnx wheel; see docs/onnx.md).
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

echo "== cargo fmt --check, cargo clippy -D warnings =="
cargo fmt --all --check
cargo clippy --workspace --all-targets --release -- -D warnings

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
# The release-archive test fetches through the pcam binary the Rust tests built.
(cd training && PCAM_BIN="$ROOT/target/release/pcam" "$TRAIN_VENV/bin/python" -m pytest -q tests)

echo "== ONNX Runtime backend (cargo test --features onnx) =="
ONNX_DIR="$ROOT/target/onnx-test"
mkdir -p "$ONNX_DIR"
(cd training && "$TRAIN_VENV/bin/python" -m pcam_train.export_onnx --synthetic-seed 1234 \
    --out "$ONNX_DIR/synthetic-1234.onnx" >/dev/null 2>"$ONNX_DIR/export.log" \
    && "$TRAIN_VENV/bin/python" -m pcam_train.export_onnx --weights ../models/pcam-default.safetensors \
    --out "$ONNX_DIR/pcam-default.onnx" >/dev/null 2>>"$ONNX_DIR/export.log") \
    || { cat "$ONNX_DIR/export.log" >&2; echo "error: the ONNX export failed" >&2; exit 1; }
ORT_DYLIB_PATH="$("$TRAIN_VENV/bin/python" -c 'import glob, os, onnxruntime; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so*")))[0])')"
export ORT_DYLIB_PATH
export PCAM_ONNX_SYNTHETIC="$ONNX_DIR/synthetic-1234.onnx"
export PCAM_ONNX_DEFAULT="$ONNX_DIR/pcam-default.onnx"
export PCAM_ONNX_REQUIRED=1
cargo test --release -p pcam-core --features onnx --lib onnx
cargo test --release --features onnx --test onnx_parity
cargo test --release -p pcam-cli --features onnx --test onnx_backend
# The Python bindings with the onnx feature: a second wheel, into the torch venv (numpy, pytest).
ONNX_WHEELS="$(mktemp -d)"
"${PCAM_PY_VENV:-$ROOT/.venv-py}/bin/maturin" build --release --quiet --features onnx \
    -o "$ONNX_WHEELS" --interpreter "$TRAIN_VENV/bin/python"
"$TRAIN_VENV/bin/python" -m pip install --quiet --force-reinstall --no-deps "$ONNX_WHEELS"/pcam-*.whl
rm -rf "$ONNX_WHEELS"
"$TRAIN_VENV/bin/python" -m pytest -q crates/pcam-py/tests/test_onnx_backend.py
echo "== all tests passed =="
