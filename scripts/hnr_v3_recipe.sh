# Sourced by scripts/hnr_future_views_ab.sh and scripts/hnr_ablations_v3.sh: HNR version 3's
# training recipe in one place (assets/hnr/README.md: 80 training houses from seed 2000, 4 rooms,
# 32 viewpoints, the 16 densest samples per ray, lr 3e-4, CLIP version 2) and the export of a
# run's model file. Needs BIN, NPROC and CLIP set by the caller; LR [3e-4] sets the learning rate.

log() { echo "[$(date -u +%H:%M:%S)] $*"; }

# hnr_v3_train RUN STEPS [hnr-pretrain options...]: train (or resume, when RUN/checkpoint.pt
# exists) under torchrun, then write RUN/model.pt (the weights and CLIP SHA-256, no optimizer).
hnr_v3_train() {
  local run=$1 steps=$2
  shift 2
  local resume=()
  if [ -f "$run/checkpoint.pt" ]; then resume=(--resume); fi
  log "hnr-pretrain $*, $steps steps -> $run"
  OMP_NUM_THREADS=1 "$BIN/torchrun" --standalone --nproc-per-node "$NPROC" -m hnr_taichi.cli.pretrain \
    --run-dir "$run" --clip "$CLIP" --model small --train-seed 2000 --n-houses 80 \
    --n-rooms 4 --nodes-per-house 32 --densest-per-ray 16 --steps "$steps" --lr "${LR:-3e-4}" \
    --threads 1 --log-every 20 --checkpoint-every 100 --no-progress "$@" "${resume[@]}"
  "$BIN/python" -c "import sys
from hnr_taichi.pretrain import clip_file_sha256, export_model
export_model(sys.argv[1], sys.argv[2], clip_sha256=clip_file_sha256(sys.argv[3]))" \
    "$run/checkpoint.pt" "$run/model.pt" "$CLIP"
}
