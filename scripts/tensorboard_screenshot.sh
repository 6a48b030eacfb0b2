#!/usr/bin/env bash
# A PNG of TensorBoard's time-series page for a folder of event files, taken with headless
# Chromium (Debian/Ubuntu: apt-get install chromium). Usage:
#   scripts/tensorboard_screenshot.sh LOGDIR OUT.png
# e.g. scripts/tensorboard_screenshot.sh runs/hnr_v3/run assets/pictures/tensorboard_hnr.png
# (LOGDIR is searched recursively: a run folder shows its tensorboard/ events as one run)
set -euo pipefail
logdir=${1:?usage: $0 LOGDIR OUT.png}
out=${2:?usage: $0 LOGDIR OUT.png}
cd "$(dirname "$0")/.."
browser=$(command -v chromium || command -v chromium-browser || command -v google-chrome || true)
if [ -z "$browser" ]; then
  echo "tensorboard_screenshot: no chromium found; install it (apt-get install chromium)" >&2
  exit 1
fi
[ -d "$logdir" ] || { echo "tensorboard_screenshot: no such folder: $logdir" >&2; exit 1; }
port=$(.venv/bin/python -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
.venv/bin/tensorboard --logdir "$logdir" --port "$port" --host 127.0.0.1 >/dev/null 2>&1 &
tb=$!
trap 'kill $tb 2>/dev/null || true' EXIT
for _ in $(seq 60); do
  curl -sf "http://127.0.0.1:$port/" >/dev/null 2>&1 && break
  sleep 1
done
sleep 10  # TensorBoard reads the event files after it starts serving
url="http://127.0.0.1:$port/?darkMode=false"
mkdir -p "$(dirname "$out")"
"$browser" --headless=new --no-sandbox --disable-gpu --hide-scrollbars --window-size=1600,1100 \
  --virtual-time-budget=25000 --screenshot="$out" "$url#timeseries" >/dev/null 2>&1
[ -s "$out" ] || { echo "tensorboard_screenshot: chromium wrote no picture" >&2; exit 1; }
echo "wrote $out"
