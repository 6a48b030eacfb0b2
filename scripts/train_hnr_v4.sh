#!/usr/bin/env bash
# HNR version 4 (assets/hnr/hnr_small_v4.pt): version 3 continued in two stages of 1,500
# optimizer steps of two ranks on its own 80 training houses, with the future views anywhere
# reachable up to 6.5 m (hnr-pretrain --future-views reachable, as hnr-eval places them)
# instead of at the walk's candidates:
#   stage 1: from assets/hnr/hnr_small_v3.pt, lr 3e-4, seed 1 (the "reachable" arm of
#            scripts/hnr_future_views_ab.sh, the same run folder: a finished A/B is reused);
#   stage 2: from stage 1, lr 1e-4, seed 2.
# Then hnr-eval on the shipped held-out houses (5000-5005) with v3 paired (--compare v3=...),
# and on 12 houses (5000-5011, the A/B's) with v3 as the baseline and both stages paired.
#
# Each stage resumes from its checkpoint when killed, so running the script again continues
# (about 25 min per stage on two quiet cores). Variables [defaults]:
#   AB [runs/hnr_ab: stage 1 is AB/reachable]  OUT [runs/hnr_v4]  NPROC [2]
#   STEPS [1500 per stage]  HOUSES [6 and 12 held-out houses for the two evaluations]
# Example (a smoke run): STEPS=2 HOUSES="1 1" AB=runs/v4_smoke/ab OUT=runs/v4_smoke bash scripts/train_hnr_v4.sh
# Ship: cp OUT/run/model.pt assets/hnr/hnr_small_v4.pt (assets/hnr/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
AB=${AB:-runs/hnr_ab}
OUT=${OUT:-runs/hnr_v4}
NPROC=${NPROC:-2}
STEPS=${STEPS:-1500}
HOUSES=${HOUSES:-6 12}
read -r houses6 houses12 extra <<< "$HOUSES"
if [ -z "${houses12:-}" ] || [ -n "${extra:-}" ]; then
  echo "HOUSES: expected two house counts (the two evaluations), got '$HOUSES'" >&2
  exit 2
fi
CLIP=assets/clip/synthetic_clip_v2.pt
V3=assets/hnr/hnr_small_v3.pt
mkdir -p "$OUT"
# shellcheck source=scripts/hnr_v3_recipe.sh
source scripts/hnr_v3_recipe.sh

LR=3e-4 hnr_v3_train "$AB/reachable" "$STEPS" --seed 1 --init "$V3" --future-views reachable
LR=1e-4 hnr_v3_train "$OUT/run" "$STEPS" --seed 2 --init "$AB/reachable/model.pt" --future-views reachable

log "hnr-eval: version 4 on $houses6 held-out houses from 5000, v3 paired"
OMP_NUM_THREADS=$NPROC "$BIN/hnr-eval" --checkpoint "$OUT/run/model.pt" --clip "$CLIP" \
  --n-houses "$houses6" --episodes-per-house 4 --per-bin 2 --compare "v3=$V3" --threads "$NPROC" \
  --out "$OUT/eval6"
log "hnr-eval: v3 and both stages on $houses12 held-out houses from 5000"
OMP_NUM_THREADS=$NPROC "$BIN/hnr-eval" --checkpoint "$V3" --clip "$CLIP" \
  --n-houses "$houses12" --episodes-per-house 4 --per-bin 2 --k-values 4 \
  --compare "stage1=$AB/reachable/model.pt" "v4=$OUT/run/model.pt" --threads "$NPROC" \
  --out "$OUT/eval12"
log "done: $OUT/eval6/eval.json, $OUT/eval12/eval.json"
