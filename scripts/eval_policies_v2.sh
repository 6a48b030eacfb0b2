#!/usr/bin/env bash
# The evaluation of the policies trained by scripts/train_policies_v2.sh, on the version-2
# val_unseen set (300 paths in 10 held-out houses), rendered live (never the atlas), with the
# shipped waypoint predictor's candidates; every policy with its own and with swapped
# instructions; one row per training seed, then the seeds pooled (vln-eval --pool-seeds).
#
# Each (variant, seed) runs in SHARDS processes (every SHARDS-th episode); a finished shard
# (its results.json) is kept, so running the script again continues. Variables [defaults]:
#   RUNS [runs/pol_v2: the training runs, <variant>_s<seed>/policy.pt]  OUT [runs/eval_v2]
#   FROM [runs; shipped: the shipped files assets/policy/v2/policy_<variant>_s<seed>.pt instead]
#   VARIANTS ["single_view gt_lookahead"]  SEEDS ["0 1 2"]  SHARDS [2]  LIMIT [all episodes]
#   INSTRUCTIONS [both]  HNR [assets/hnr/hnr_small_v4.pt, the default; the README's tables:
#   assets/hnr/hnr_small_v3.pt]
#   HNR_POLICY [gt_lookahead: hnr_lookahead runs the <HNR_POLICY>_s<seed> policy on HNR's
#   predicted features]
#   TARGET [soft; hard: the hard-target policies <variant>_hard_s<seed>]
#   CANDIDATE_ONLY [0; 1: candidate scores only, no path-branch max over lookahead nodes]
#   TAG [none; a word such as hnr4 that tells this run's rows from others, e.g. another HNR]
#   Rows are labelled "<variant>[ hard][ cand][ TAG] s<seed>", folders
#   <variant>[_hard][_cand][_TAG]_s<seed>_<shard>.
#   The lookahead rows' notes (results.md) also count the decisions at which the path-branch
#   max and the candidate-only rule would choose differently, and the margin of the best
#   lookahead node's score over its candidate's: where they never differ, the candidate-only
#   run takes the same actions.
# Example:
#   VARIANTS=single_view SEEDS=0 LIMIT=60 bash scripts/eval_policies_v2.sh   # a quick look
#   FROM=shipped VARIANTS=hnr_lookahead SEEDS=2 bash scripts/eval_policies_v2.sh   # no training
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
RUNS=${RUNS:-runs/pol_v2}
OUT=${OUT:-runs/eval_v2}
VARIANTS=${VARIANTS:-single_view gt_lookahead}
SEEDS=${SEEDS:-0 1 2}
SHARDS=${SHARDS:-2}
LIMIT=${LIMIT:-}
INSTRUCTIONS=${INSTRUCTIONS:-both}
HNR=${HNR:-assets/hnr/hnr_small_v4.pt}
HNR_POLICY=${HNR_POLICY:-gt_lookahead}
TARGET=${TARGET:-soft}
CANDIDATE_ONLY=${CANDIDATE_ONLY:-0}
TAG=${TAG:-}
case "$TAG" in *[!A-Za-z0-9]*) echo "TAG: expected letters and digits only, got $TAG" >&2; exit 2 ;; esac
FROM=${FROM:-runs}
case "$FROM" in runs) ;; shipped) ;; *) echo "FROM: expected runs or shipped, got $FROM" >&2; exit 2 ;; esac
case "$TARGET" in soft) suffix="" tag="" ;; hard) suffix="_hard" tag=" hard" ;; *) echo "TARGET: expected soft or hard, got $TARGET" >&2; exit 2 ;; esac
case "$CANDIDATE_ONLY" in 0) ;; 1) ;; *) echo "CANDIDATE_ONLY: expected 0 or 1, got $CANDIDATE_ONLY" >&2; exit 2 ;; esac
EPISODES=assets/episodes_v2/val_unseen.json.gz
export OMP_NUM_THREADS=1
mkdir -p "$OUT"

log() { echo "[$(date -u +%H:%M:%S)] $*"; }

folders=()
for seed in $SEEDS; do
  for variant in $VARIANTS; do
    trained=$variant
    extra=()
    if [ "$variant" = hnr_lookahead ]; then trained=$HNR_POLICY; extra=(--hnr "$HNR"); fi
    policy="$RUNS/${trained}${suffix}_s$seed/policy.pt"
    if [ "$FROM" = shipped ]; then policy="assets/policy/v2/policy_${trained}${suffix}_s$seed.pt"; fi
    name="$variant$suffix" label="$variant$tag"
    if [ "$CANDIDATE_ONLY" = 1 ]; then extra+=(--candidate-only); name+="_cand" label+=" cand"; fi
    if [ -n "$TAG" ]; then name+="_$TAG" label+=" $TAG"; fi
    if [ ! -f "$policy" ]; then
      log "skipping $variant seed $seed: $policy not found (train it first)"
      continue
    fi
    if [ -n "$LIMIT" ]; then extra+=(--limit "$LIMIT"); fi
    pids=()
    for ((i = 0; i < SHARDS; i++)); do
      dir="$OUT/${name}_s${seed}_$i"
      folders+=("$dir")
      if [ -f "$dir/results.json" ]; then continue; fi
      log "vln-eval $variant seed $seed shard $i/$SHARDS -> $dir"
      "$BIN/vln-eval" --episodes "$EPISODES" --houses-dir assets/episodes_v2/houses \
        --waypoints assets/policy/waypoints.pt --max-decisions 10 --variants "$variant" \
        --policy "$policy" --label "$label s$seed" --instructions "$INSTRUCTIONS" \
        --shard "$i/$SHARDS" --quiet --out "$dir" "${extra[@]}" > "$dir.log" 2>&1 &
      pids+=($!)
    done
    for pid in "${pids[@]}"; do wait "$pid"; done
  done
done
if [ ${#folders[@]} -eq 0 ]; then
  log "no policy to evaluate"
  exit 1
fi
# the pooled report holds every finished shard under OUT (this run's and earlier ones)
done_dirs=()
for f in "$OUT"/*_s*_*/results.json; do [ -f "$f" ] && done_dirs+=("$(dirname "$f")"); done
log "merge ${#done_dirs[@]} shards -> $OUT/pooled"
"$BIN/vln-eval" --merge "${done_dirs[@]}" --pool-seeds --out "$OUT/pooled"
log "done"
