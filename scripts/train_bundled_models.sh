#!/usr/bin/env bash
# Reproduce the bundled iiwa models (rndf/models/*.safetensors) and their reports.
#
#   scripts/train_bundled_models.sh            # both models, on CPU (hours on 2 cores)
#   DEVICE=cuda scripts/train_bundled_models.sh
#
# The datasets are regenerated from their seeds (identical checksums); an interrupted
# training resumes with the same command. On the CPU the gradients come from the
# C kernel (rndf-train fit --native auto; the stages before 1.3.0 used torch's autograd,
# equal to float32 rounding).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}

"$BIN/rndf-train" data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
"$BIN/rndf-train" data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

train() {  # train K VERSION MAX_MINUTES BATCH LR CLIP EPOCHS[:CLOSE_WEIGHT[:LINK_WEIGHTS]]... :
  #          one cosine schedule per stage, each stage resumed from the last with --epochs
  #          re-stretched (a warm restart), as the bundled runs were; BATCH, LR and CLIP are
  #          every stage's --batch-size, peak --lr and --clip-grad-norm (0: off); CLOSE_WEIGHT
  #          is the stage's --close-weight (default 1), LINK_WEIGHTS its --link-weights
  #          (default all 1); the last stage writes the bundled VERSION
  local k=$1 bundled_version=$2 minutes=$3 batch=$4 lr=$5 clip=$6 out=runs/iiwa-rndf-k$1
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
}
# K=64 (2.0.0): from scratch in one cosine schedule of 150 epochs, batch 1,024 at a peak
# learning rate of 5e-3, each step's gradient clipped to norm 0.5, the close outputs weighted 4
# (the bundled run: epochs 1-98 in one session, 99-150 resumed in the next; 1.6.0 and earlier
# were warm-restarted stages at batch 4,096 and 2e-3, in git history before this line changed)
train 64 2.0.0 0 1024 5e-3 0.5 150:4
# K=128: 36 epochs within an 85-minute budget (it stopped after 35), then re-stretched to
# 50 (1.1.0), to 92 (1.2.0), to 160 (1.3.0), then to 275 (1.4.0; the bundled run went
# 160 -> 250 -> 265 -> 275, re-stretched within its first 17 epochs), then with the close
# outputs weighted 4 to 364 (1.5.0; the bundled run went 275 -> 372, re-stretched to 364
# after epoch 285) and to 400 (1.6.0; the bundled run was stopped by its time budget, as
# --max-minutes 523, after epoch 396) and to 545 (1.7.0; the bundled run went 396 -> 555,
# re-stretched to 530 after epoch 404 and to 545 after 450) and to 689 (1.8.0; the bundled run
# went 545 -> 690, re-stretched to 712 after epoch 552, and was stopped by --run-minutes 110
# after 689) and to 835 (1.9.0; the bundled run went 689 -> 825, re-stretched to 835 after
# epoch 758), to 995 (1.10.0), to 1160 (1.11.0), to 1320 (1.12.0), to 1479 (1.13.0; the
# bundled run was scheduled to 1480 and stopped by --run-minutes 115 after 1479), to 1629
# (1.14.0; scheduled to 1640 and stopped by --run-minutes 110 after 1629) and to 1784 (1.15.0;
# scheduled to 1790 and stopped by --run-minutes 110 after 1784), then with links 5, 6 and 7
# weighted 3, 4 and 4 to 1922 (1.16.0; scheduled to 1945 and stopped by --run-minutes 105
# after 1922)
train 128 1.16.0 85 4096 2e-3 0 36 50 92 160 275 364:4 400:4 545:4 689:4 835:4 995:4 1160:4 1320:4 \
    1479:4 1629:4 1784:4 1922:4:1,1,1,1,1,3,4,4
