#!/usr/bin/env bash
# The navigation policies at scale, end to end: training episodes in 40 fresh houses, their
# feature atlas, then the policies on the atlas with graph moves under torchrun (2 ranks).
#
# Every step resumes where a killed run stopped (the generator keeps each finished house, the
# atlas builds only missing or stale entries, the trainings continue from their checkpoints),
# so running the script again continues the chain. Variables (defaults in brackets):
#   DATA [assets/episodes_v2: the shipped training set; another folder is generated first]
#   ATLAS [runs/atlas_nav]  OUT [runs/pol_v2]
#   VARIANTS ["single_view gt_lookahead"]  SEEDS ["0 1 2"]  ITERATIONS [1250]
#   BATCH [8 per rank: 16 episodes per iteration, 20,000 episodes in 1,250 iterations]
#   NPROC [2]  HNR [assets/hnr/hnr_small_v3.pt, for VARIANTS containing hnr_lookahead]
#   TARGET [soft; hard: the hard-target ablation, runs named <variant>_hard_s<seed>; lookahead
#     variants only: without lookahead nodes the hard target is the soft one, the same loss]
# Example:
#   bash scripts/train_policies_v2.sh                      # everything, in order
#   VARIANTS=single_view SEEDS=0 bash scripts/train_policies_v2.sh
#   VARIANTS=gt_lookahead SEEDS=0 TARGET=hard bash scripts/train_policies_v2.sh   # the ablation
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
DATA=${DATA:-assets/episodes_v2}
ATLAS=${ATLAS:-runs/atlas_nav}
OUT=${OUT:-runs/pol_v2}
VARIANTS=${VARIANTS:-single_view gt_lookahead}
SEEDS=${SEEDS:-0 1 2}
ITERATIONS=${ITERATIONS:-1250}
BATCH=${BATCH:-8}
NPROC=${NPROC:-2}
HNR=${HNR:-assets/hnr/hnr_small_v3.pt}
TARGET=${TARGET:-soft}
case "$TARGET" in soft) suffix="" ;; hard) suffix="_hard" ;; *) echo "TARGET: expected soft or hard, got $TARGET" >&2; exit 2 ;; esac
if [ "$TARGET" = hard ] && [[ " $VARIANTS " == *" single_view "* ]]; then
  echo "TARGET=hard: expected lookahead VARIANTS (gt_lookahead, hnr_lookahead); for single_view the hard target is the soft one (no lookahead nodes: the same loss)" >&2
  exit 2
fi
CLIP=assets/clip/synthetic_clip_v2.pt
export OMP_NUM_THREADS=1

log() { echo "[$(date -u +%H:%M:%S)] $*"; }

# 1. training episodes: 40 houses (seeds 200-239, disjoint from every evaluation set) x 170
#    paths x 3 instructions, targets hidden from the previous node (as assets/episodes_v2)
if [ ! -f "$DATA/train.json.gz" ]; then
  log "episodes -> $DATA"
  "$BIN/python" -m vln_policy.episodes.make_dataset --out "$DATA" --splits train \
    --train-house-seed 200 --n-train-houses 40 --paths-per-house 170 \
    --instructions-per-path 3 --hidden-targets --workers "$NPROC" --quiet
fi

# 2. the feature atlas of those houses at the policies' 112 px (embedding and view_depth for
#    every variant; grid, depth and rgb_points only for the HNR variant's feature cloud)
stores=(embedding view_depth)
case " $VARIANTS " in *" hnr_lookahead "*) stores+=(grid depth rgb_points) ;; esac
log "atlas (${stores[*]}) -> $ATLAS"
"$BIN/hnr-atlas" --houses "$DATA"/houses/house_s2??_r6.json --seeds "" --resolution 112 \
  --stores "${stores[@]}" --clip "$CLIP" --out "$ATLAS" --workers "$NPROC" --no-progress

# 3. the policies: imitation with DAgger on the atlas, graph-level moves, instruction-map
#    matching; evaluation (vln-eval) renders live and never reads the atlas
for seed in $SEEDS; do
  for variant in $VARIANTS; do
    run="$OUT/${variant}${suffix}_s$seed"
    extra=()
    if [ "$variant" = hnr_lookahead ]; then extra=(--hnr "$HNR"); fi
    log "policy $variant seed $seed -> $run"
    "$BIN/torchrun" --standalone --nproc-per-node "$NPROC" -m vln_policy.cli.train policy \
      --episodes "$DATA/train.json.gz" --houses-dir "$DATA/houses" --atlas "$ATLAS" \
      --controller graph --clip "$CLIP" --waypoints assets/policy/waypoints.pt \
      --variant "$variant" --target "$TARGET" --seed "$seed" --iterations "$ITERATIONS" \
      --batch-size "$BATCH" \
      --teacher-start 1.0 --teacher-end 0.5 --teacher-decay-iterations $((ITERATIONS * 4 / 5)) \
      --match-weight 0.5 --checkpoint-every 25 --no-progress --out "$run" "${extra[@]}"
  done
done
log "done"
