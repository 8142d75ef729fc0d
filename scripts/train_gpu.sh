#!/usr/bin/env bash
# A short training run (about 10 minutes) on a machine with a CUDA GPU, continuing the bundled
# model, that brings its resumable checkpoint back in pieces small enough for a file transfer.
#
#   bash scripts/train_gpu.sh stage-data                 # here: copy the training data into .gpu-data/
#   OUT=DIR PCAM_DATA=.gpu-data bash scripts/train_gpu.sh   # on the GPU machine: train, split into DIR
#   bash scripts/train_gpu.sh join DIR                   # here: reassemble and check the checkpoint
#
# Environment: OUT (required for the run), PCAM_DATA (the training data: shared/data's objects,
# stanford_bunny and lidar_pair_koide), PCAM_TRAIN_DEVICE (default cuda), PCAM_TRAIN_WALL_S
# (default 480 s of data plus steps), PCAM_TRAIN_CONFIG (default training/configs/gpu-short.json),
# PYTHON (default python3; it needs torch, numpy and safetensors).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-python3}
CHUNK=${PCAM_CHUNK:-15M}   # the device tool brings back files of at most 16 MiB

case "${1:-run}" in
stage-data)
    src=${PCAM_DATA:-/work/shared/data}
    dest="$ROOT/.gpu-data"
    mkdir -p "$dest"
    for d in objects stanford_bunny lidar_pair_koide; do
        [ -d "$src/$d" ] || { echo "error: $src/$d not found (set PCAM_DATA)" >&2; exit 1; }
        cp -r "$src/$d" "$dest/"
    done
    du -sh "$dest"
    ;;
join)
    dir=${2:?usage: train_gpu.sh join DIR [DEST]}
    dest=${3:-$ROOT/training/runs/gpu-short/checkpoints/last.pt}
    mkdir -p "$(dirname "$dest")"
    cat "$dir"/last.pt.part-* > "$dest.tmp"
    want=$(cut -d' ' -f1 "$dir/last.pt.sha256")
    got=$(sha256sum "$dest.tmp" | cut -d' ' -f1)
    [ "$want" = "$got" ] || { rm -f "$dest.tmp"; echo "error: checksum mismatch ($got, expected $want)" >&2; exit 1; }
    mv "$dest.tmp" "$dest"
    echo "checkpoint $dest (sha256 $got)"
    ;;
run)
    OUT=${OUT:?set OUT to the folder that comes back}
    mkdir -p "$OUT"
    if [ -n "${PCAM_DATA:-}" ]; then PCAM_DATA=$(cd "$PCAM_DATA" && pwd); export PCAM_DATA; fi
    run_dir=$(mktemp -d)/gpu-short
    config=${PCAM_TRAIN_CONFIG:-$ROOT/training/configs/gpu-short.json}
    cd "$ROOT/training"
    "$PYTHON" - <<'PY' | tee "$OUT/train-log.txt"
import torch
print("torch", torch.__version__, "cuda", torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else "")
PY
    set +e
    PYTHONUNBUFFERED=1 "$PYTHON" -m pcam_train.train --config "$config" --run-dir "$run_dir" \
        --device "${PCAM_TRAIN_DEVICE:-cuda}" --max-wall-s "${PCAM_TRAIN_WALL_S:-480}" >> "$OUT/train-log.txt" 2>&1
    rc=$?
    set -e
    tail -n 5 "$OUT/train-log.txt"
    ckpt="$run_dir/checkpoints/last.pt"
    [ -f "$ckpt" ] || { echo "error: training wrote no checkpoint (exit $rc)" >&2; exit 1; }
    cp "$run_dir/metrics.jsonl" "$OUT/metrics.jsonl"
    (cd "$run_dir/checkpoints" && sha256sum last.pt) > "$OUT/last.pt.sha256"
    split -b "$CHUNK" -d "$ckpt" "$OUT/last.pt.part-"
    ls -l "$OUT"
    exit $rc
    ;;
*)
    echo "usage: train_gpu.sh [run|stage-data|join DIR [DEST]]" >&2
    exit 2
    ;;
esac
