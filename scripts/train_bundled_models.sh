#!/usr/bin/env bash
# Reproduce the bundled iiwa models (rndf/models/*.safetensors) and their reports.
#
#   scripts/train_bundled_models.sh            # both models, on CPU (hours on 2 cores)
#   DEVICE=cuda scripts/train_bundled_models.sh
#
# The datasets are regenerated from their seeds (identical checksums); an interrupted
# training resumes with the same command (RESUME=1).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}

"$BIN/rndf-train" data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
"$BIN/rndf-train" data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

train() {  # train K EPOCHS
  local k=$1 epochs=$2 out=runs/iiwa-rndf-k$1
  local resume=()
  [ -f "$out/state.pt" ] && resume=(--resume)
  "$BIN/rndf-train" fit --data data/iiwa-train --arch rndf --k "$k" --out "$out" \
    --epochs "$epochs" --epoch-samples 4000000 --batch-size 4096 --lr 2e-3 \
    --device "$DEVICE" --threads "$THREADS" --model-id "iiwa-rndf-k$k" "${resume[@]}"
  cp "$out/best.safetensors" "rndf/models/iiwa-rndf-k$k.safetensors"
  "$BIN/rndf-train" eval --model "rndf/models/iiwa-rndf-k$k.safetensors" --data data/iiwa-test \
    --out "docs/models/iiwa-rndf-k$k" --threads "$THREADS" --record
}
train 64 "${EPOCHS_K64:-50}"
train 128 "${EPOCHS_K128:-36}"
