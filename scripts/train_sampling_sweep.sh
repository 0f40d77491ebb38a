#!/usr/bin/env bash
# Sampling that favours some links, at one equal budget: RNDF K=64 trained from scratch for
# EPOCHS x 4 M samples with the bundled 2.0.0 recipe (batch 1,024, peak 5e-3, clipping at 0.5,
# close outputs weighted 4), once per entry of SAMPLINGS, then evaluated on the same held-out
# set. An entry is "uniform" or LINKS:FACTOR, e.g. 5,6,7:3 (the samples within 100 mm of links
# 5, 6 or 7 drawn 3 times as often: rndf-train fit --oversample-links/--oversample-factor).
# The question it answers: does the distal links' error fall, against the first link's (the
# worst / first ratio target, docs/models/README.md)?
#
#   scripts/train_sampling_sweep.sh                                 # the default SAMPLINGS
#   SAMPLINGS="uniform" scripts/train_sampling_sweep.sh &           # two cores: split them,
#   SAMPLINGS="5,6,7:3" scripts/train_sampling_sweep.sh             # then run it once more
#
# Runs go to runs/sampling-e$EPOCHS-<entry>; re-running resumes unfinished ones. The table is
# written to docs/models/sampling-e$EPOCHS.md (rndf-train compare).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}
EPOCHS=${EPOCHS:-20}
SAMPLINGS=${SAMPLINGS:-uniform 5,6,7:3 4,5,6,7:6}

"$BIN/rndf-train" data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
"$BIN/rndf-train" data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

reports=()
for sampling in $SAMPLINGS; do
  if [ "$sampling" = uniform ]; then
    name=sampling-e$EPOCHS-uniform over=()
  else
    links=${sampling%%:*} factor=${sampling#*:}
    name=sampling-e$EPOCHS-l${links//,/}-x$factor
    over=(--oversample-links "$links" --oversample-factor "$factor")
  fi
  out=runs/$name resume=()
  [ -f "$out/state.pt" ] && resume=(--resume)
  if [ ! -f "$out/summary.json" ]; then  # written when a run ends
    "$BIN/rndf-train" fit --data data/iiwa-train --arch rndf --k 64 --out "$out" \
      --epochs "$EPOCHS" --epoch-samples 4000000 --batch-size 1024 --lr 5e-3 --clip-grad-norm 0.5 \
      --close-weight 4 "${over[@]}" --device "$DEVICE" --threads "$THREADS" --model-id "$name" \
      --quiet "${resume[@]}"
  fi
  "$BIN/rndf-train" eval --model "$out/best.safetensors" --data data/iiwa-test \
    --out "$out/eval" --threads "$THREADS" --iso-configs 0 > /dev/null
  reports+=("$out/eval/report.json")
done
"$BIN/rndf-train" compare "${reports[@]}" --out "docs/models/sampling-e$EPOCHS.md" \
  --title "Sampling that favours links, RNDF K=64, $EPOCHS epochs x 4 M samples"
