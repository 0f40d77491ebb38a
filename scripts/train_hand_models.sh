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
# logs, the resumable state.pt) live in $RNDF_RUNS/allegro-<chain>-<version> (default runs/, ignored by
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

chain() {  # chain NAME CONFIGS POINTS_PER_LINK EPOCHS K HEAD_WIDTHS VERSION: data, fit (resumed), ship when finished
  local name=$1 configs=$2 points=$3 robot=allegro-$1 out=$RUNS/allegro-$1-$7 EPOCHS=${EPOCHS:-$4} k=$5 heads=$6 version=$7
  local data_args=(${DATA_ARGS_OF[$name]:-})
  "$BIN/rndf-train" data --robot "$robot" --configs "$configs" --points-per-link "$points" \
    --seed 0 --out "data/$robot-train" --quiet "${data_args[@]}"
  "$BIN/rndf-train" data --robot "$robot" --configs 1000 --points-per-link "$points" \
    --seed 1 --out "data/$robot-test" --quiet "${data_args[@]}"
  local resume=()
  [ -f "$out/state.pt" ] && resume=(--resume)
  # the arm's K=64 2.0.0 recipe at this chain's K: batch 1,024, peak 5e-3 in one cosine schedule, gradients
  # clipped to 0.5, the outputs within 100 mm weighted 4; 4 M samples an epoch
  "$BIN/rndf-train" fit --data "data/$robot-train" --arch rndf --k "$k" --head-widths "$heads" --out "$out" \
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
  # 4.0.0: the finger and thumb with heads 16-16 (3.0.0: every chain K=24 with heads 24-16-8;
  # 2.0.0: K=32 fingers and thumb, K=64 palm; 1.0.0: all K=64)
  "$BIN/python" scripts/make_composite.py --model-version 4.0.0
  "$BIN/rndf-train" data --robot iiwa-allegro --configs 1000 --seed 1 --out data/iiwa-allegro-test --quiet
  "$BIN/rndf-train" eval --model rndf/models/iiwa-allegro.composite.json --data data/iiwa-allegro-test \
    --out docs/models/iiwa-allegro --threads "$THREADS" --record
}

# chain        configurations  points per link (x links = points per configuration)
# (the palm has no joints: its configurations are all alike, so it takes more points per one)
# and epochs of 4 M samples in one cosine schedule (EPOCHS=N overrides them). The shipped runs
# trained so, each in one schedule, one thread each on the 2-core machine, side by side: finger
# and thumb 4.0.0 (22 December 2026) 15.9 min each, the palm 2.0.0 (21 December) 30.1 min after
# 12.5 min of data generation.
declare -A CONFIGS=([palm]=20000 [finger]=48000 [thumb]=48000)
declare -A POINTS=([palm]=200 [finger]=25 [thumb]=25)
declare -A EPOCHS_OF=([palm]=30 [finger]=40 [thumb]=40)
# the global feature size K, the heads' widths (the passed feature, then the tail's hidden
# widths) and the version shipped: every chain at K=24; the finger and thumb (4.0.0) with heads
# 16-16 (a 16-wide passed feature, one hidden layer of 16), the palm (2.0.0) 24-16-8. Before: all
# three with heads 24-16-8 (finger and thumb 3.0.0, 0.52 and 0.55 mm; the composite's dd/dq near
# the hand 8.7x the arm's values, 7.5x with 4.0.0 and the compiled box bound); the paper's heads
# (64-32-16-8) at K=32 for the finger and thumb (2.0.0) and K=64 for the palm (1.0.0), 0.16-0.37 mm
# against a 1.0 mm target, 13x; all K=64 (1.0.0), 17-20x (docs/bench/composite, docs/models/README.md)
declare -A K_OF=([palm]=24 [finger]=24 [thumb]=24)
declare -A HEADS_OF=([palm]=24,16,8 [finger]=16,16 [thumb]=16,16)
# the palm (2.0.0) is trained over the whole hand's reach, not its own: its box then holds every
# finger's, so wherever a finger's network answers the palm's does too (1.0.0, over its own reach,
# answered 37 % of the points within 0.15 m of the palm from its bounding spheres)
declare -A DATA_ARGS_OF=([palm]="--workspace-of allegro")
declare -A VERSION_OF=([palm]=2.0.0 [finger]=4.0.0 [thumb]=4.0.0)
for name in "${@:-palm finger thumb composite}"; do
  for one in $name; do
    if [ "$one" = composite ]; then composite
    else chain "$one" "${CONFIGS[$one]}" "${POINTS[$one]}" "${EPOCHS_OF[$one]}" "${K_OF[$one]}" "${HEADS_OF[$one]}" \
      "${VERSION_OF[$one]}"; fi
  done
done
