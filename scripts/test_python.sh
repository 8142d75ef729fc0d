#!/usr/bin/env bash
# Builds the `pcam` Python package (crates/pcam-py, maturin) into a fresh virtual environment and
# runs its pytest tests (crates/pcam-py/tests).
#
#   bash scripts/test_python.sh [--reuse] [PYTEST ARGS...]
#
# * The venv is .venv-py at the repo root (gitignored). It is recreated on every run, with
#   `pip install maturin numpy pytest mypy` and `ray` (the pcam[ray] extra) from the package index;
#   --reuse keeps an existing one.
# * The extension is built with `maturin build --release` (it reuses the workspace's target/, so
#   only pcam-py and what changed are recompiled) and the abi3 wheel is installed with pip.
# * Env: PYTHON (the interpreter for the venv, default python3), PCAM_PY_VENV (another venv path).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

REUSE=0
if [ "${1:-}" = "--reuse" ]; then
    REUSE=1
    shift
fi
VENV="${PCAM_PY_VENV:-$ROOT/.venv-py}"
BASE_PY="${PYTHON:-python3}"

t0=$(date +%s)
if [ "$REUSE" = 0 ] || [ ! -x "$VENV/bin/python" ]; then
    echo "== fresh venv: $VENV =="
    rm -rf "$VENV"
    "$BASE_PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet maturin numpy pytest mypy
    # pcam.distributed runs batches on Ray (tests/test_distributed.py start a local cluster).
    "$VENV/bin/python" -m pip install --quiet "ray>=2.9"
fi
PY="$VENV/bin/python"
t1=$(date +%s)

echo "== maturin build --release (abi3 wheel) =="
WHEELS="$(mktemp -d)"
trap 'rm -rf "$WHEELS"' EXIT
"$VENV/bin/maturin" build --release --quiet -o "$WHEELS" --interpreter "$PY"
"$PY" -m pip install --quiet --force-reinstall --no-deps "$WHEELS"/pcam-*.whl
"$PY" -c 'import pcam; print("installed pcam", pcam.__version__, "bundled model:", pcam.has_bundled_model())'
t2=$(date +%s)

echo "== stubs: mypy.stubtest pcam._pcam against the built extension =="
if ! "$PY" -c 'import mypy' 2>/dev/null; then
    "$PY" -m pip install --quiet mypy
fi
# From a folder without crates/pcam-py/python, so that the installed package is checked.
(cd "$WHEELS" && "$PY" -m mypy.stubtest pcam._pcam)

echo "== pytest crates/pcam-py/tests =="
# This venv has ray (installed above): the Ray tests must run, not skip.
PCAM_RAY_REQUIRED=1 "$PY" -m pytest -q crates/pcam-py/tests "$@"
t3=$(date +%s)
echo "== python tests passed: venv $((t1 - t0)) s, build + install $((t2 - t1)) s, tests $((t3 - t2)) s =="
