#!/usr/bin/env bash
# The paper's HNR ablations at the scale of version 3: a model without the relative positional
# embedding (--no-use-pos-embedding) and one with K = 6 nearest features, each trained from
# scratch exactly as assets/hnr/hnr_small_v3.pt was (80 training houses, 11,000 steps of two
# ranks, the 16 densest samples per ray, CLIP version 2), then hnr-eval renders v3 and both on
# the same future views of held-out houses: their rows (--no-pos-checkpoint, --k-checkpoints,
# K = 1 / 2 at inference from v3) and each ablation minus v3, paired, per distance bin and
# coverage group with a bootstrap over episodes (--compare).
#
# Each training resumes from its checkpoint when killed, so running the script again
# continues (about 2.5 h per training on two cores). Variables [defaults]:
#   STEPS [11000]  OUT [runs/hnr_abl_v3]  NPROC [2]  HOUSES [6 held-out houses, seeds 5000-5005,
#   those of the shipped v3 figures]  ARMS ["no_pos k6"]
# Their pairings with v3: eval.json["comparisons"]["no_pos_embedding"] and ["trained_k6"].
# Example (a smoke run):
#   STEPS=2 HOUSES=1 OUT=runs/hnr_abl_smoke bash scripts/hnr_ablations_v3.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
STEPS=${STEPS:-11000}
OUT=${OUT:-runs/hnr_abl_v3}
NPROC=${NPROC:-2}
HOUSES=${HOUSES:-6}
ARMS=${ARMS:-no_pos k6}
CLIP=assets/clip/synthetic_clip_v2.pt
BASE=assets/hnr/hnr_small_v3.pt
mkdir -p "$OUT"
# shellcheck source=scripts/hnr_v3_recipe.sh
source scripts/hnr_v3_recipe.sh

evalargs=()
names=()
for arm in $ARMS; do
  case "$arm" in
    no_pos) extra=(--no-use-pos-embedding) ;;
    k6) extra=(--k-neighbors 6) ;;
    *) echo "ARMS: expected no_pos and/or k6, got $arm" >&2; exit 2 ;;
  esac
  run="$OUT/$arm"
  hnr_v3_train "$run" "$STEPS" "${extra[@]}"
  # hnr-eval pairs --no-pos-checkpoint with v3 itself (comparisons["no_pos_embedding"]); the
  # K = 6 model gets its row in the K table and its pairing through --compare
  case "$arm" in
    no_pos) evalargs+=(--no-pos-checkpoint "$run/model.pt") ;;
    k6) evalargs+=(--k-checkpoints "6=$run/model.pt" --compare "trained_k6=$run/model.pt") ;;
  esac
  names+=("$arm")
done

log "hnr-eval: v3 and ${names[*]} on the same future views of $HOUSES held-out houses"
OMP_NUM_THREADS=$NPROC "$BIN/hnr-eval" --checkpoint "$BASE" --clip "$CLIP" \
  --n-houses "$HOUSES" --episodes-per-house 4 --per-bin 2 "${evalargs[@]}" \
  --threads "$NPROC" --out "$OUT/eval"
log "done: $OUT/eval/eval.json"
