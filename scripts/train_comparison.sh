#!/usr/bin/env bash
# The paper's architecture comparison (Table I) at one equal budget: RNDF K=64 and the two
# baselines (multi-head MLP, Neural-JSDF) trained on the same data with the same optimiser,
# schedule, seed and number of samples, then evaluated on the same held-out set.
#
#   scripts/train_comparison.sh                 # EPOCHS=10 x 4 M samples each, CPU, 1 thread
#   DEVICE=cuda EPOCHS=70 scripts/train_comparison.sh
#   ARCHS="rndf njsdf" EPOCHS=20 scripts/train_comparison.sh &    # two cores: split the archs,
#   ARCHS=multihead EPOCHS=20 scripts/train_comparison.sh         # then run it once more for the table
#
# Runs go to runs/compare-e$EPOCHS-<arch>; re-running resumes unfinished ones. The table is
# written to docs/models/comparison-e$EPOCHS.md (rndf-train compare).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}
EPOCHS=${EPOCHS:-10}
ARCHS=${ARCHS:-rndf multihead njsdf}

"$BIN/rndf-train" data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
"$BIN/rndf-train" data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

reports=()
for arch in $ARCHS; do
  out=runs/compare-e$EPOCHS-$arch
  resume=()
  [ -f "$out/state.pt" ] && resume=(--resume)
  if [ ! -f "$out/summary.json" ]; then  # written when a run ends
    "$BIN/rndf-train" fit --data data/iiwa-train --arch "$arch" --k 64 --out "$out" \
      --epochs "$EPOCHS" --epoch-samples 4000000 --batch-size 4096 --lr 2e-3 \
      --device "$DEVICE" --threads "$THREADS" --model-id "compare-e$EPOCHS-$arch" --quiet "${resume[@]}"
  fi
  "$BIN/rndf-train" eval --model "$out/best.safetensors" --data data/iiwa-test \
    --out "$out/eval" --threads "$THREADS" > /dev/null
  reports+=("$out/eval/report.json")
done
"$BIN/rndf-train" compare "${reports[@]}" --out "docs/models/comparison-e$EPOCHS.md"
