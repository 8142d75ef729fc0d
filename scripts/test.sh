#!/usr/bin/env bash
# Runs every test of the project, in stages, each timed (`== stage NAME: N s ==`, a summary and
# the total at the end, also when a stage fails):
#   fmt+clippy  formatting (cargo fmt --check) and lints (clippy, warnings are errors);
#   layers      scripts/layers.py's own tests (scripts/test_layers.py), `layers.py --check` (no
#               import circle between files, no non-test function over 120 lines in pcam-core,
#               pcam-cli, pcam-py and pcam-models: a failure (PCAM_LAYERS_STRICT=0 makes it a
#               report) and scripts/check_links.py (the documentation's relative links);
#   rust        the Rust workspace: cargo test --workspace --release (the numeric tests are slow
#               unoptimised);
#   python      the Python package: scripts/test_python.sh builds the extension with maturin into
#               its virtualenv and runs crates/pcam-py/tests;
#   training    the torch side: training/tests in a virtualenv with torch, numpy, safetensors,
#               onnx and onnxruntime (incl. the ONNX export checked by onnxruntime against torch);
#   onnx        the ONNX Runtime backend (feature onnx): the graphs exported in that venv,
#               ORT_DYLIB_PATH pointed at the onnxruntime wheel's library, then the ONNX tests of
#               pcam-core, the integration suite, the CLI and the Python bindings (an onnx wheel;
#               see docs/onnx.md).
# Virtualenvs are keyed by what they install: .venv-train-<sha1 of training/requirements.txt,
# pytest and the base Python's version> (and .venv-py-<...> for the package, see
# scripts/test_python.sh). One that finished installing (its .complete file) is reused as it is,
# so a second run installs nothing; a new requirements file makes a new venv (older ones stay:
# delete .venv-*-* to reclaim the space). PCAM_TRAIN_VENV names another venv (then it is
# created if missing and brought up to date with pip every run).
# The torch install (large) runs in the background while the Rust tests build.
# Parts a machine lacks on purpose: PCAM_ABSENT (see training/tests/absent_parts.py; .ci/run
# sets it from the machine). Under CI=true, a Python test that skips for a part not named there
# fails.
# Usage: bash scripts/test.sh [STAGE...]   (default: every stage, in the order above; e.g.
#        `bash scripts/test.sh layers training` runs those two. The onnx stage needs the venvs of
#        the python and training stages, and the training stage the pcam binary of the rust one.)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"
BASE_PY="${PYTHON:-python3}"
ALL_STAGES=(fmt+clippy layers rust python training onnx)
if [ "$#" -gt 0 ]; then
    STAGES=("$@")
    for s in "${STAGES[@]}"; do
        [[ " ${ALL_STAGES[*]} " == *" $s "* ]] || { echo "unknown stage: $s (${ALL_STAGES[*]})" >&2; exit 2; }
    done
else
    STAGES=("${ALL_STAGES[@]}")
fi
want() { [[ " ${STAGES[*]} " == *" $1 "* ]]; }

# --------------------------------------------------------------------------------------------
# stage timing
# --------------------------------------------------------------------------------------------
T_START=$(date +%s)
STAGE=""
STAGE_T0=0
STAGE_TIMES=()

stage_end() {
    if [ -n "$STAGE" ]; then
        local dt=$(($(date +%s) - STAGE_T0))
        echo "== stage $STAGE: $dt s =="
        STAGE_TIMES+=("$(printf '%-11s %5d s' "$STAGE" "$dt")")
        STAGE=""
    fi
}

stage() {
    stage_end
    STAGE="$1"
    STAGE_T0=$(date +%s)
    echo "== $1: $2 =="
}

summary() {
    local rc=$?
    local failed="$STAGE"
    stage_end
    echo "== stage times =="
    local line
    for line in "${STAGE_TIMES[@]}"; do
        echo "   $line"
    done
    echo "== total: $(($(date +%s) - T_START)) s =="
    if [ "$rc" -ne 0 ] && [ -n "$failed" ]; then
        echo "== FAILED in stage $failed (exit $rc) ==" >&2
    fi
}
trap summary EXIT

# --------------------------------------------------------------------------------------------
# the torch venv, keyed by its requirements, installed in the background
# --------------------------------------------------------------------------------------------
TRAIN_REQS="training/requirements.txt"
TRAIN_EXTRA="pytest"
if [ -n "${PCAM_TRAIN_VENV:-}" ]; then
    TRAIN_VENV="$PCAM_TRAIN_VENV"
    TRAIN_KEYED=0
else
    TRAIN_KEY="$({ cat "$TRAIN_REQS"; echo "$TRAIN_EXTRA"; "$BASE_PY" -c 'import sys; print(sys.version)'; } | sha1sum | cut -c1-12)"
    TRAIN_VENV="$ROOT/.venv-train-$TRAIN_KEY"
    TRAIN_KEYED=1
fi
TRAIN_LOG="$(mktemp)"
TRAIN_TIME="$(mktemp)"
if want training || want onnx; then (
    set -e
    t0=$(date +%s)
    if [ "$TRAIN_KEYED" = 1 ] && [ -f "$TRAIN_VENV/.complete" ]; then
        echo "reused $TRAIN_VENV" >"$TRAIN_TIME"
        exit 0
    fi
    if [ "$TRAIN_KEYED" = 1 ]; then
        rm -rf "$TRAIN_VENV"   # an install that did not finish
    fi
    if [ ! -x "$TRAIN_VENV/bin/python" ]; then
        "$BASE_PY" -m venv "$TRAIN_VENV"
    fi
    "$TRAIN_VENV/bin/python" -m pip install --quiet --upgrade pip
    # shellcheck disable=SC2086
    "$TRAIN_VENV/bin/python" -m pip install --quiet -r "$TRAIN_REQS" $TRAIN_EXTRA
    touch "$TRAIN_VENV/.complete"
    echo "installed $TRAIN_VENV in $(($(date +%s) - t0)) s" >"$TRAIN_TIME"
) >"$TRAIN_LOG" 2>&1 &
    TRAIN_SETUP=$!
fi

echo "== parts absent on purpose (PCAM_ABSENT): ${PCAM_ABSENT:-none}; CI=${CI:-} =="

if want fmt+clippy; then
    stage fmt+clippy "cargo fmt --check, cargo clippy -D warnings"
    cargo fmt --all --check
    cargo clippy --workspace --all-targets --release -- -D warnings
fi

# 1 once issue #31's import circles and long functions are gone: then layers.py --check fails CI.
LAYERS_STRICT="${PCAM_LAYERS_STRICT:-1}"
if want layers; then
    stage layers "layers.py --check (strict: $LAYERS_STRICT), check_links.py"
    "$BASE_PY" -m unittest discover -s scripts -p 'test_*.py'
    if [ "$LAYERS_STRICT" = 1 ]; then
        "$BASE_PY" scripts/layers.py --check --top 5
    else
        "$BASE_PY" scripts/layers.py --check --top 5 \
            || echo "== layers: the above is a report (PCAM_LAYERS_STRICT=1 makes it fail) =="
    fi
    "$BASE_PY" scripts/check_links.py
fi

if want rust; then
    stage rust "cargo test --workspace --release"
    cargo test --workspace --release
fi

PY_VENV="$(bash scripts/test_python.sh --print-venv)"
if want python; then
    stage python "python package (maturin + pytest)"
    bash scripts/test_python.sh
fi

if want training || want onnx; then
    stage train-venv "the training venv (installed in the background since the start)"
    if ! wait "$TRAIN_SETUP"; then
        cat "$TRAIN_LOG" >&2
        echo "error: could not install the training requirements" >&2
        exit 1
    fi
    echo "training venv: $(cat "$TRAIN_TIME")"
    rm -f "$TRAIN_LOG" "$TRAIN_TIME"
fi

if want training; then
    stage training "torch twin and training (pytest)"
    # The release-archive test fetches through the pcam binary the Rust tests built.
    (cd training && PCAM_BIN="$ROOT/target/release/pcam" "$TRAIN_VENV/bin/python" -m pytest -q tests)
fi

if ! want onnx; then
    stage_end
    echo "== the tests of stages ${STAGES[*]} passed =="
    exit 0
fi
stage onnx "ONNX Runtime backend (cargo test --features onnx)"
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
# --workspace with the members' onnx features: the same feature resolution as the rust stage's
# `cargo test --workspace`, plus onnx, so that the dependencies it built are reused (a single
# package, -p, resolves the shared dependencies' features differently and rebuilds them).
ONNX_FEATURES="onnx,pcam-core/onnx,pcam-cli/onnx"
cargo test --release --workspace --features "$ONNX_FEATURES" --lib onnx
cargo test --release --workspace --features "$ONNX_FEATURES" --test onnx_parity --test onnx_backend
# The Python bindings with the onnx feature: a second wheel, into the torch venv (numpy, pytest),
# on the artifacts of the two commands above (the same features: scripts/wheel_features.py).
"$BASE_PY" scripts/wheel_features.py --wheel-features onnx --test-features "$ONNX_FEATURES"
ONNX_WHEELS="$(mktemp -d)"
"$PY_VENV/bin/maturin" build --release --quiet --features onnx \
    -o "$ONNX_WHEELS" --interpreter "$TRAIN_VENV/bin/python"
"$TRAIN_VENV/bin/python" -m pip install --quiet --force-reinstall --no-deps "$ONNX_WHEELS"/pcam-*.whl
rm -rf "$ONNX_WHEELS"
"$TRAIN_VENV/bin/python" -m pytest -q crates/pcam-py/tests/test_onnx_backend.py
stage_end
echo "== all tests passed =="
