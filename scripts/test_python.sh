#!/usr/bin/env bash
# Builds the `pcam` Python package (crates/pcam-py, maturin) into a virtual environment and runs
# its pytest tests (crates/pcam-py/tests).
#
#   bash scripts/test_python.sh [--fresh] [PYTEST ARGS...]
#   bash scripts/test_python.sh --print-venv      # the venv's path (for scripts/test.sh)
#
# * The venv is keyed by what it installs: .venv-py-<sha1 of the requirement list below and the
#   base Python's version> at the repo root (gitignored). One that finished installing (its
#   .complete file) is reused as it is, so a second run installs nothing; --fresh recreates it.
#   (--reuse, the old opt-in to reuse, is accepted and does nothing.)
# * The extension is built with `maturin build --release` (it reuses the workspace's target/, so
#   only pcam-py and what changed are recompiled) and the abi3 wheel is installed with pip. First
#   scripts/wheel_features.py checks that the wheel resolves the shared dependencies' features as
#   `cargo test --workspace` does (else the wheel compiles ~40 crates a second time).
# * Env: PYTHON (the interpreter for the venv, default python3), PCAM_PY_VENV (another venv path:
#   created if missing, brought up to date with pip every run).
# * The default wheel has no onnx feature: its ONNX tests are declared absent here
#   (PCAM_ABSENT gains "onnx"); scripts/test.sh runs them with an onnx wheel.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

# maturin, numpy, pytest, mypy (stubtest); ray: pcam.distributed runs batches on Ray (the pcam[ray]
# extra; tests/test_distributed.py start a local cluster).
REQUIREMENTS=(maturin numpy pytest mypy "ray>=2.9")

FRESH=0
PRINT=0
case "${1:-}" in
    --fresh) FRESH=1; shift ;;
    --reuse) shift ;;
    --print-venv) PRINT=1; shift ;;
esac
BASE_PY="${PYTHON:-python3}"
if [ -n "${PCAM_PY_VENV:-}" ]; then
    VENV="$PCAM_PY_VENV"
    KEYED=0
else
    KEY="$({ printf '%s\n' "${REQUIREMENTS[@]}"; "$BASE_PY" -c 'import sys; print(sys.version)'; } | sha1sum | cut -c1-12)"
    VENV="$ROOT/.venv-py-$KEY"
    KEYED=1
fi
if [ "$PRINT" = 1 ]; then
    echo "$VENV"
    exit 0
fi

t0=$(date +%s)
if [ "$KEYED" = 1 ] && [ "$FRESH" = 0 ] && [ -f "$VENV/.complete" ]; then
    echo "== reused venv: $VENV =="
else
    echo "== venv: $VENV =="
    if [ "$KEYED" = 1 ] || [ "$FRESH" = 1 ]; then
        rm -rf "$VENV"
    fi
    if [ ! -x "$VENV/bin/python" ]; then
        "$BASE_PY" -m venv "$VENV"
    fi
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet "${REQUIREMENTS[@]}"
    touch "$VENV/.complete"
fi
PY="$VENV/bin/python"
t1=$(date +%s)

echo "== maturin build --release (abi3 wheel) =="
"$PY" scripts/wheel_features.py
WHEELS="$(mktemp -d)"
trap 'rm -rf "$WHEELS"' EXIT
"$VENV/bin/maturin" build --release --quiet -o "$WHEELS" --interpreter "$PY"
"$PY" -m pip install --quiet --force-reinstall --no-deps "$WHEELS"/pcam-*.whl
"$PY" -c 'import pcam; print("installed pcam", pcam.__version__, "bundled model:", pcam.has_bundled_model())'
t2=$(date +%s)

echo "== stubs: mypy.stubtest pcam._pcam against the built extension =="
# From a folder without crates/pcam-py/python, so that the installed package is checked.
(cd "$WHEELS" && "$PY" -m mypy.stubtest pcam._pcam)

echo "== pytest crates/pcam-py/tests =="
# This venv has ray (installed above): the Ray tests must run, not skip. The default wheel has no
# onnx feature: those tests run in scripts/test.sh's onnx stage.
PCAM_RAY_REQUIRED=1 PCAM_ABSENT="${PCAM_ABSENT:+$PCAM_ABSENT,}onnx" "$PY" -m pytest -q crates/pcam-py/tests "$@"
t3=$(date +%s)
echo "== python tests passed: venv $((t1 - t0)) s, build + install $((t2 - t1)) s, stubtest + tests $((t3 - t2)) s =="
