#!/usr/bin/env bash
# Where should pre-training put its future views? An A/B from HNR version 3: two continuations
# of assets/hnr/hnr_small_v3.pt on its own 80 training houses, the same steps, seed and
# settings, one with the future views at the walk's candidates (1-3 m along straight navigable
# segments, how v3 was trained) and one with them anywhere reachable up to 6.5 m, walls between
# allowed (hnr-pretrain --future-views reachable: where hnr-eval places them); then hnr-eval
# renders v3 and both continuations on the same future views of held-out houses and reports
# each continuation minus v3, paired, per distance bin and coverage group (--compare).
#
# Each training resumes from its checkpoint when killed, so running the script again
# continues. Variables [defaults]:
#   STEPS [1500 optimizer steps of 2 ranks per arm]  OUT [runs/hnr_ab]  NPROC [2]
#   HOUSES [12 held-out houses for hnr-eval, seeds 5000-5011]  MODES ["candidates reachable"]
# Example:
#   STEPS=200 OUT=runs/hnr_ab_quick bash scripts/hnr_future_views_ab.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
STEPS=${STEPS:-1500}
OUT=${OUT:-runs/hnr_ab}
NPROC=${NPROC:-2}
HOUSES=${HOUSES:-12}
MODES=${MODES:-candidates reachable}
CLIP=assets/clip/synthetic_clip_v2.pt
INIT=assets/hnr/hnr_small_v3.pt
mkdir -p "$OUT"
# shellcheck source=scripts/hnr_v3_recipe.sh
source scripts/hnr_v3_recipe.sh

compare=()
for mode in $MODES; do
  case "$mode" in candidates | reachable) ;; *) echo "MODES: expected candidates and/or reachable, got $mode" >&2; exit 2 ;; esac
  run="$OUT/$mode"
  hnr_v3_train "$run" "$STEPS" --seed 1 --init "$INIT" --future-views "$mode"
  compare+=("$mode=$run/model.pt")
done

log "hnr-eval: v3 and ${compare[*]} on the same future views of $HOUSES held-out houses"
OMP_NUM_THREADS=$NPROC "$BIN/hnr-eval" --checkpoint "$INIT" --clip "$CLIP" \
  --n-houses "$HOUSES" --episodes-per-house 4 --per-bin 2 --k-values 4 \
  --compare "${compare[@]}" --threads "$NPROC" --out "$OUT/eval"
log "done: $OUT/eval/eval.json"
