#!/usr/bin/env bash
# Training recipes at one equal budget: RNDF K=64 trained from scratch for EPOCHS x 4 M samples
# with each (batch size, peak learning rate) in RECIPES, the same data, seed, warm-up and cosine
# schedule otherwise, then evaluated on the same held-out set. How far a recipe gets in a fixed
# number of samples, and in how many minutes, is what decides whether CPU training fits in hours.
#
#   scripts/train_recipe_sweep.sh                              # the default RECIPES, 20 epochs
#   RECIPES="1024:4e-3 512:4e-3" EPOCHS=60 scripts/train_recipe_sweep.sh
#   RECIPES="4096:2e-3" scripts/train_recipe_sweep.sh &        # two cores: split the recipes,
#   RECIPES="1024:2e-3" scripts/train_recipe_sweep.sh          # then run it once more for the table
#
# Runs go to runs/recipe-e$EPOCHS-b<batch>-lr<lr>; re-running resumes unfinished ones. The table
# is written to docs/models/recipes-e$EPOCHS.md (rndf-train compare).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}
EPOCHS=${EPOCHS:-20}
RECIPES=${RECIPES:-4096:2e-3 4096:6e-3 1024:2e-3 1024:4e-3}

"$BIN/rndf-train" data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
"$BIN/rndf-train" data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

reports=()
for recipe in $RECIPES; do
  batch=${recipe%%:*} lr=${recipe#*:}
  name=recipe-e$EPOCHS-b$batch-lr$lr out=runs/recipe-e$EPOCHS-b$batch-lr$lr
  resume=()
  [ -f "$out/state.pt" ] && resume=(--resume)
  if [ ! -f "$out/summary.json" ]; then  # written when a run ends
    "$BIN/rndf-train" fit --data data/iiwa-train --arch rndf --k 64 --out "$out" \
      --epochs "$EPOCHS" --epoch-samples 4000000 --batch-size "$batch" --lr "$lr" \
      --clip-grad-norm 0 --device "$DEVICE" --threads "$THREADS" --model-id "$name" --quiet "${resume[@]}"
  fi
  "$BIN/rndf-train" eval --model "$out/best.safetensors" --data data/iiwa-test \
    --out "$out/eval" --threads "$THREADS" --iso-configs 0 > /dev/null
  reports+=("$out/eval/report.json")
done
"$BIN/rndf-train" compare "${reports[@]}" --out "docs/models/recipes-e$EPOCHS.md" \
  --title "Training recipes, RNDF K=64, $EPOCHS epochs x 4 M samples"
