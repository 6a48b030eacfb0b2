#!/usr/bin/env bash
# Set up hnr-taichi on a fresh Debian/Ubuntu machine: the system libraries open3d needs
# (headless rendering included), a virtual environment in .venv and an editable install with
# the dev extra. Safe to run again: each step is skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

pkgs=(libusb-1.0-0 libgl1 libgomp1 libegl1 libvulkan1 mesa-vulkan-drivers)
if command -v dpkg-query >/dev/null 2>&1; then
  missing=()
  for p in "${pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ "${#missing[@]}" -gt 0 ]; then
    echo "setup: installing system libraries: ${missing[*]}"
    sudo_cmd=""
    [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}"
  fi
else
  echo "setup: no dpkg here; install these libraries with your package manager: ${pkgs[*]}" >&2
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi

stamp=.venv/.hnr-setup-stamp
want="$(sha256sum pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && .venv/bin/python -c "import hnr_taichi" 2>/dev/null; then
  echo "setup: .venv is up to date"
  exit 0
fi
# a fresh venv takes about 7.5 GB (torch and torchvision are a CUDA build on x86_64): say so
# before pip fails half-way with "No space left on device"
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  free_kb=$(df -Pk .venv | awk 'NR==2 {print $4}')
  if [ -n "$free_kb" ] && [ "$free_kb" -lt $((8 * 1024 * 1024)) ]; then
    echo "setup: warning: $((free_kb / 1024)) MB free under $(pwd)/.venv; the install needs about 7,500 MB" >&2
  fi
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch and torchvision first, pinned to the builds this kind of machine has on local disk
# (an unpinned torch would download several GB); other machines get them from PyPI.
.venv/bin/python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
.venv/bin/python -m pip install -q -e ".[dev]"
echo "$want" > "$stamp"
echo "setup: done ($(.venv/bin/python -c 'import torch, taichi; print("torch", torch.__version__)' 2>/dev/null | tail -1))"
