#!/usr/bin/env bash
# Reproduce the Allegro hand's chain models (rndf/models/chains/allegro-*.safetensors), which
# the iiwa-allegro composite (rndf/models/iiwa-allegro.composite.json) serves, and their reports.
#
#   scripts/train_hand_models.sh                  # palm, finger and thumb, then the composite
#   scripts/train_hand_models.sh finger thumb     # only these chains
#   scripts/train_hand_models.sh composite        # only the composite (once the chains are shipped)
#   RUN_MINUTES=50 scripts/train_hand_models.sh finger   # this session's share; run it again to go on
#   DEVICE=cuda scripts/train_hand_models.sh
#
# One finger model serves the index, middle and ring fingers (the same chain at three mounts,
# rndf/arm_hand.py). Datasets are regenerated from their seeds into data/; runs (checkpoints,
# logs, the resumable state.pt) live in $RNDF_RUNS/allegro-<chain> (default runs/, ignored by
# git). An interrupted run resumes with the same command. A run that has finished its epochs
# is copied to rndf/models/chains/, evaluated on its held-out set into docs/models/<model id>/
# with the figures recorded in the checkpoint, and its log.csv and summary.json are copied
# beside the report.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}
RUNS=${RNDF_RUNS:-runs}
RUN_MINUTES=${RUN_MINUTES:-0}

chain() {  # chain NAME CONFIGS POINTS_PER_LINK EPOCHS K VERSION: data, fit (resumed), ship when finished
  local name=$1 configs=$2 points=$3 robot=allegro-$1 out=$RUNS/allegro-$1 EPOCHS=${EPOCHS:-$4} k=$5 version=$6
  "$BIN/rndf-train" data --robot "$robot" --configs "$configs" --points-per-link "$points" \
    --seed 0 --out "data/$robot-train" --quiet
  "$BIN/rndf-train" data --robot "$robot" --configs 1000 --points-per-link "$points" \
    --seed 1 --out "data/$robot-test" --quiet
  local resume=()
  [ -f "$out/state.pt" ] && resume=(--resume)
  # the arm's K=64 2.0.0 recipe at this chain's K: batch 1,024, peak 5e-3 in one cosine schedule, gradients
  # clipped to 0.5, the outputs within 100 mm weighted 4; 4 M samples an epoch
  "$BIN/rndf-train" fit --data "data/$robot-train" --arch rndf --k "$k" --out "$out" \
    --epochs "$EPOCHS" --epoch-samples 4000000 --batch-size 1024 --lr 5e-3 --clip-grad-norm 0.5 \
    --close-weight 4 --patience 1000 --device "$DEVICE" --threads "$THREADS" \
    --model-id "$robot" --model-version "$version" --run-minutes "$RUN_MINUTES" --quiet "${resume[@]}"
  if ! "$BIN/python" - "$out/summary.json" "$EPOCHS" <<'PY'
import json, sys
summary = json.load(open(sys.argv[1]))
sys.exit(0 if summary.get("epochs_done", summary.get("epochs", 0)) >= int(sys.argv[2]) else 1)
PY
  then
    echo "$robot: not finished; run this command again to resume" >&2
    return 0
  fi
  mkdir -p rndf/models/chains
  cp "$out/best.safetensors" "rndf/models/chains/$robot.safetensors"
  "$BIN/rndf-train" eval --model "rndf/models/chains/$robot.safetensors" --data "data/$robot-test" \
    --out "docs/models/$robot" --threads "$THREADS" --record
  cp "$out/log.csv" "docs/models/$robot/training-log.csv"
  cp "$out/summary.json" "docs/models/$robot/training-summary.json"
}

composite() {  # the iiwa-allegro composite over the arm model and the chain models, evaluated
  #             against exact ground truth of the whole system
  for model in palm finger thumb; do
    [ -f "rndf/models/chains/allegro-$model.safetensors" ] || { echo "composite: allegro-$model not shipped yet" >&2; return 0; }
  done
  # 2.0.0: the K=32 finger and thumb models (1.0.0 had K=64 ones)
  "$BIN/python" scripts/make_composite.py --model-version 2.0.0
  "$BIN/rndf-train" data --robot iiwa-allegro --configs 1000 --seed 1 --out data/iiwa-allegro-test --quiet
  "$BIN/rndf-train" eval --model rndf/models/iiwa-allegro.composite.json --data data/iiwa-allegro-test \
    --out docs/models/iiwa-allegro --threads "$THREADS" --record
}

# chain        configurations  points per link (x links = points per configuration)
# (the palm has no joints: its configurations are all alike, so it takes more points per one)
# and epochs of 4 M samples in one cosine schedule (EPOCHS=N overrides them). The shipped finger
# and thumb runs changed their schedule's length on resume, as the machine was slower than
# planned: the finger trained epochs 1-12 of an 80-epoch schedule, 13 of a 40-epoch one, then
# 14-24 of 24; the thumb 1-8 of 80, 9 of 40, 10-24 of 24 (each --resume re-stretches the cosine
# to the new --epochs); the palm 1-30 of 30. A rerun of this script trains each in one schedule
# (docs/models/README.md).
declare -A CONFIGS=([palm]=20000 [finger]=48000 [thumb]=48000)
declare -A POINTS=([palm]=200 [finger]=25 [thumb]=25)
declare -A EPOCHS_OF=([palm]=30 [finger]=24 [thumb]=24)
# the global feature size K and the version shipped: the fingers and the thumb at K=32 (2.0.0;
# 1.0.0 was K=64, at 0.15-0.18 mm against a 1.0 mm target, and the composite's dd/dq near the
# hand cost 17-20x the arm's values with it: docs/bench/composite), the palm at K=64 (1.0.0)
declare -A K_OF=([palm]=64 [finger]=32 [thumb]=32)
declare -A VERSION_OF=([palm]=1.0.0 [finger]=2.0.0 [thumb]=2.0.0)
for name in "${@:-palm finger thumb composite}"; do
  for one in $name; do
    if [ "$one" = composite ]; then composite
    else chain "$one" "${CONFIGS[$one]}" "${POINTS[$one]}" "${EPOCHS_OF[$one]}" "${K_OF[$one]}" "${VERSION_OF[$one]}"; fi
  done
done
