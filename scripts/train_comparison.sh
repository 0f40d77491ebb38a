#!/usr/bin/env bash
# The paper's architecture comparison (Table I) at one equal budget: RNDF K=64 and the two
# baselines (multi-head MLP, Neural-JSDF) trained on the same data with the same optimiser,
# recipe, schedule, seed and number of samples, then evaluated on the same held-out set.
#
#   scripts/train_comparison.sh                 # EPOCHS=10 x 4 M samples each, CPU, 1 thread
#   DEVICE=cuda EPOCHS=70 scripts/train_comparison.sh
#   ARCHS="rndf njsdf" EPOCHS=20 scripts/train_comparison.sh &    # two cores: split the archs,
#   ARCHS=multihead EPOCHS=20 scripts/train_comparison.sh         # the later one writes the whole table
#
# The recipe: BATCH (4096), LR (peak, 2e-3), CLIP (--clip-grad-norm, 0: off), CLOSE_WEIGHT (1) and
# PATIENCE (15), the first comparisons' (e10, e20, e60). The bundled K=64 2.0.0's recipe, for
# the baselines, with that model's own report as the RNDF row (its command is this one's):
#
#   NAME=e150-r2 EPOCHS=150 BATCH=1024 LR=5e-3 CLIP=0.5 CLOSE_WEIGHT=4 PATIENCE=1000 COMPILE=1 \
#     ARCHS="multihead njsdf" REPORTS=docs/models/iiwa-rndf-k64/report.json scripts/train_comparison.sh
#
# OVERSAMPLE=LINKS:FACTOR (e.g. 4,5,6,7:6) draws the samples within 100 mm of those links FACTOR
# times as often (--oversample-links, --oversample-factor; default: uniform). K=64 2.0.0's recipe
# with links 4-7 drawn 6x, beside 2.0.0 itself (docs/models/README.md, "Sampling that favours links"):
#
#   NAME=e150-r2-l4567-x6 EPOCHS=150 BATCH=1024 LR=5e-3 CLIP=0.5 CLOSE_WEIGHT=4 PATIENCE=1000 \
#     ARCHS=rndf OVERSAMPLE=4,5,6,7:6 REPORTS=docs/models/iiwa-rndf-k64/report.json \
#     scripts/train_comparison.sh
#
# K (64) is RNDF's feature size (the baselines have none). K=128 2.0.0's recipe with links 4-7
# drawn 6x, beside 2.0.0 itself, one thread beside another run:
#
#   NAME=e150-r2-k128-l4567-x6 K=128 EPOCHS=150 BATCH=1024 LR=5e-3 CLIP=0.5 CLOSE_WEIGHT=4 \
#     PATIENCE=1000 ARCHS=rndf OVERSAMPLE=4,5,6,7:6 REPORTS=docs/models/iiwa-rndf-k128/report.json \
#     scripts/train_comparison.sh
#
# Runs go to $RNDF_RUNS/compare-$NAME-<arch> (NAME: e$EPOCHS; RNDF_RUNS: runs, ignored by git,
# by default); re-running resumes unfinished ones, including those stopped by RUN_MINUTES
# (--run-minutes, a session's share; 0: no limit).
# COMPILE=1 trains with --compile (torch.compile: the baselines' autograd step about 1.3x
# faster on CPU; the same samples and schedule). The table is written to
# docs/models/comparison-$NAME.md (rndf-train compare), with any REPORTS (report.json files) first,
# then every finished run of this NAME, whichever call trained it.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
DEVICE=${DEVICE:-auto}
THREADS=${THREADS:-1}
RUNS=${RNDF_RUNS:-runs}
EPOCHS=${EPOCHS:-10}
K=${K:-64}
NAME=${NAME:-e$EPOCHS}
ARCHS=${ARCHS:-rndf multihead njsdf}
BATCH=${BATCH:-4096}
LR=${LR:-2e-3}
CLIP=${CLIP:-0}
CLOSE_WEIGHT=${CLOSE_WEIGHT:-1}
PATIENCE=${PATIENCE:-15}
RUN_MINUTES=${RUN_MINUTES:-0}
COMPILE=${COMPILE:-0}
OVERSAMPLE=${OVERSAMPLE:-}
read -r -a reports <<< "${REPORTS:-}"

"$BIN/rndf-train" data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
"$BIN/rndf-train" data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

finished() {  # finished RUN_DIR: its last invocation ran its schedule out or stopped early
  "$BIN/python" - "$1/summary.json" <<'PY'
import json, pathlib, sys
path = pathlib.Path(sys.argv[1])
sys.exit(0 if path.exists() and json.loads(path.read_text())["stop_reason"] in ("epochs", "early stop") else 1)
PY
}

compile=()
[ "$COMPILE" = 1 ] && compile=(--compile)
oversample=()
[ -n "$OVERSAMPLE" ] && oversample=(--oversample-links "${OVERSAMPLE%%:*}" --oversample-factor "${OVERSAMPLE#*:}")
unfinished=0
for arch in $ARCHS; do
  out=$RUNS/compare-$NAME-$arch
  resume=()
  [ -f "$out/state.pt" ] && resume=(--resume)
  if ! finished "$out"; then
    "$BIN/rndf-train" fit --data data/iiwa-train --arch "$arch" --k "$K" --out "$out" \
      --epochs "$EPOCHS" --epoch-samples 4000000 --batch-size "$BATCH" --lr "$LR" \
      --clip-grad-norm "$CLIP" --close-weight "$CLOSE_WEIGHT" --patience "$PATIENCE" "${oversample[@]}" \
      --run-minutes "$RUN_MINUTES" --device "$DEVICE" --threads "$THREADS" "${compile[@]}" \
      --model-id "compare-$NAME-$arch" --quiet "${resume[@]}"
  fi
  if ! finished "$out"; then
    echo "$out: stopped by RUN_MINUTES; run this again to resume it" >&2
    unfinished=1
    continue
  fi
  if [ ! "$out/eval/report.json" -nt "$out/best.safetensors" ]; then  # not evaluated since it last changed
    "$BIN/rndf-train" eval --model "$out/best.safetensors" --data data/iiwa-test \
      --out "$out/eval" --threads "$THREADS" > /dev/null
  fi
done
[ $unfinished = 0 ] || exit 3
# the table: REPORTS, then every finished run of this NAME, including those of earlier calls
for arch in rndf multihead njsdf; do
  out=$RUNS/compare-$NAME-$arch
  if [ -f "$out/eval/report.json" ] && finished "$out"; then reports+=("$out/eval/report.json"); fi
done
"$BIN/rndf-train" compare "${reports[@]}" --out "docs/models/comparison-$NAME.md"
