#!/usr/bin/env bash
# Reproduce the bundled iiwa models (rndf/models/*.safetensors) and their reports.
#
#   scripts/train_bundled_models.sh            # both models, on CPU (hours on 2 cores)
#   DEVICE=cuda scripts/train_bundled_models.sh
#   RNDF_RUNS=/scratch/runs scripts/train_bundled_models.sh
#
# The datasets are regenerated from their seeds (identical checksums) into data/; the runs
# (checkpoints, logs, the resumable state.pt) live in $RNDF_RUNS/iiwa-rndf-k<K> (default
# runs/, ignored by git: states are never committed). An interrupted training resumes with
# the same command; to go on elsewhere, copy the run's folder there. The end of each model
# writes its checkpoint to rndf/models/, its report and the run's log.csv and summary.json to
# docs/models/iiwa-rndf-k<K>/ (docs/models/README.md, "Reproducing the bundled models").
# On the CPU the gradients come from the C kernel (rndf-train fit --native auto; the stages
# before 1.3.0 used torch's autograd, equal to float32 rounding).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}
RUNS=${RNDF_RUNS:-runs}

"$BIN/rndf-train" data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
"$BIN/rndf-train" data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

train() {  # train K VERSION MAX_MINUTES BATCH LR CLIP EPOCHS[:CLOSE_WEIGHT[:LINK_WEIGHTS]]... :
  #          one cosine schedule per stage, each stage resumed from the last with --epochs
  #          re-stretched (a warm restart), as the bundled runs were; BATCH, LR and CLIP are
  #          every stage's --batch-size, peak --lr and --clip-grad-norm (0: off); CLOSE_WEIGHT
  #          is the stage's --close-weight (default 1), LINK_WEIGHTS its --link-weights
  #          (default all 1); the last stage writes the bundled VERSION
  local k=$1 bundled_version=$2 minutes=$3 batch=$4 lr=$5 clip=$6 out=$RUNS/iiwa-rndf-k$1
  shift 6
  local version=1.0.0 stage=0
  for entry in "$@"; do
    local epochs=${entry%%:*} weight=1 links=() resume=()
    if [ "$entry" != "$epochs" ]; then
      local rest=${entry#*:}
      weight=${rest%%:*}
      [ "$rest" != "$weight" ] && links=(--link-weights "${rest#*:}")
    fi
    [ -f "$out/state.pt" ] && resume=(--resume)
    stage=$((stage + 1))
    [ $stage = $# ] && version=$bundled_version
    # --patience 1000: a warm restart makes the validation error worse for a while
    "$BIN/rndf-train" fit --data data/iiwa-train --arch rndf --k "$k" --out "$out" \
      --epochs "$epochs" --epoch-samples 4000000 --batch-size "$batch" --lr "$lr" \
      --clip-grad-norm "$clip" --patience 1000 --device "$DEVICE" --threads "$THREADS" \
      --model-id "iiwa-rndf-k$k" --model-version "$version" \
      --close-weight "$weight" "${links[@]}" --max-minutes "$minutes" "${resume[@]}"
    minutes=0
  done
  cp "$out/best.safetensors" "rndf/models/iiwa-rndf-k$k.safetensors"
  "$BIN/rndf-train" eval --model "rndf/models/iiwa-rndf-k$k.safetensors" --data data/iiwa-test \
    --out "docs/models/iiwa-rndf-k$k" --threads "$THREADS" --record
  cp "$out/log.csv" "docs/models/iiwa-rndf-k$k/training-log.csv"
  cp "$out/summary.json" "docs/models/iiwa-rndf-k$k/training-summary.json"
}
# K=64 (2.0.0): from scratch in one cosine schedule of 150 epochs, batch 1,024 at a peak
# learning rate of 5e-3, each step's gradient clipped to norm 0.5, the close outputs weighted 4
# (the bundled run: epochs 1-98 in one session, 99-150 resumed in the next; 1.6.0 and earlier
# were warm-restarted stages at batch 4,096 and 2e-3, in git history before this line changed)
train 64 2.0.0 0 1024 5e-3 0.5 150:4
# K=128 (2.0.0): the same recipe and command (the bundled run: epochs 1-133 on an AVX-512 Xeon,
# 134-150 resumed on an AVX2 EPYC, so a rerun matches it to float rounding, not bit for bit;
# 1.16.0 and earlier were warm-restarted stages, this script in git history at 3bd46ac)
train 128 2.0.0 0 1024 5e-3 0.5 150:4
