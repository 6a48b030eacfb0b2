#!/usr/bin/env bash
# Ship one policy of scripts/train_policies_v2.sh and its evaluation (scripts/eval_policies_v2.sh)
# into assets/policy/v2: the policy without its optimiser state (policy_<run>.pt), the run's
# config (<run>.config.json) and gzipped training log (<run>.log.jsonl.gz), and one report of
# every finished evaluation shard of it, own and swapped instructions merged
# (eval/<variant>[_hard]_s<seed>/results.json and results.md; the plot is left out).
#
# Variables [defaults]: VARIANT (single_view, gt_lookahead or hnr_lookahead: the last ships
# only its evaluation, its policy being gt_lookahead's)  SEED  TARGET [soft; hard]
#   RUNS [runs/pol_v2]  EVALS ["runs/eval_v2 runs/eval_v2_gtswap runs/eval_v2_hnrswap"]
#   DEST [assets/policy/v2]  TAG [none; the TAG of an evaluation run (eval_policies_v2.sh),
#   shipped as eval/<variant>[_hard]_<TAG>_s<seed>; hnr_lookahead only]
# Example:
#   VARIANT=gt_lookahead SEED=2 bash scripts/ship_policy_v2.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
VARIANT=${VARIANT:?VARIANT: expected single_view, gt_lookahead or hnr_lookahead}
SEED=${SEED:?SEED: expected a training seed, e.g. 2}
TARGET=${TARGET:-soft}
RUNS=${RUNS:-runs/pol_v2}
EVALS=${EVALS:-runs/eval_v2 runs/eval_v2_gtswap runs/eval_v2_hnrswap}
DEST=${DEST:-assets/policy/v2}
case "$VARIANT" in single_view | gt_lookahead | hnr_lookahead) ;; *) echo "VARIANT: expected single_view, gt_lookahead or hnr_lookahead, got $VARIANT" >&2; exit 2 ;; esac
case "$TARGET" in soft) suffix="" ;; hard) suffix="_hard" ;; *) echo "TARGET: expected soft or hard, got $TARGET" >&2; exit 2 ;; esac
TAG=${TAG:-}
case "$TAG" in *[!A-Za-z0-9]*) echo "TAG: expected letters and digits only, got $TAG" >&2; exit 2 ;; esac
if [ -n "$TAG" ] && [ "$VARIANT" != hnr_lookahead ]; then
  echo "TAG: only for VARIANT=hnr_lookahead (the other variants ship their policy), got VARIANT=$VARIANT" >&2
  exit 2
fi
name="${VARIANT}${suffix}${TAG:+_$TAG}_s$SEED"

if [ "$VARIANT" != hnr_lookahead ]; then
  run="$RUNS/$name"
  if [ ! -f "$run/policy.pt" ]; then
    echo "ship_policy_v2: $run/policy.pt not found (the training has not finished)" >&2
    exit 1
  fi
  "$BIN/python" -c "import sys
from vln_policy.checkpoints import load_policy_checkpoint
from vln_policy.model import save_policy
model, meta = load_policy_checkpoint(sys.argv[1])
save_policy(sys.argv[2], model, meta)" "$run/policy.pt" "$DEST/policy_$name.pt"
  cp "$run/config.json" "$DEST/$name.config.json"
  gzip -c "$run/log.jsonl" > "$DEST/$name.log.jsonl.gz.tmp"
  mv "$DEST/$name.log.jsonl.gz.tmp" "$DEST/$name.log.jsonl.gz"
  echo "wrote $DEST/policy_$name.pt, $name.config.json, $name.log.jsonl.gz"
fi

shards=()
for dir in $EVALS; do
  for f in "$dir/${name}"_[0-9]*/results.json; do [ -f "$f" ] && shards+=("$(dirname "$f")"); done
done
if [ ${#shards[@]} -eq 0 ]; then
  echo "ship_policy_v2: no finished evaluation shard of $name under $EVALS" >&2
  exit 1
fi
"$BIN/vln-eval" --merge "${shards[@]}" --out "$DEST/eval/$name"
rm -f "$DEST/eval/$name/results.png"
echo "merged ${#shards[@]} shards -> $DEST/eval/$name"
