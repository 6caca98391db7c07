#!/usr/bin/env bash
# Set up a fresh machine: Debian GL, allocator and browser (report tests) packages, a virtual environment in .venv,
# torch 2.13.0 first (from pip's index, or TORCH_INDEX_URL, e.g. https://download.pytorch.org/whl/cpu for the
# CPU build) so that no later requirement pulls another torch, then viewimag itself.
set -euo pipefail
cd "$(dirname "$0")/.."

PKGS="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libosmesa6 libjemalloc2 chromium"
if command -v dpkg >/dev/null 2>&1; then
  missing=$(for p in $PKGS; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
  if [ -n "$missing" ]; then
    echo "setup: installing Debian packages:" $missing
    sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends $missing >/dev/null
  fi
else
  echo "setup: not a Debian system; install EGL (Mesa) or OSMesa and jemalloc yourself" >&2
fi

PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  for candidate in python3.11 python3.12 python3.13 python3; do
    if command -v "$candidate" >/dev/null 2>&1; then PY="$candidate"; break; fi
  done
fi
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "setup: need Python >= 3.11 (got $("$PY" --version))" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PY" -m venv .venv
pip=(.venv/bin/python -m pip install -q --disable-pip-version-check)
.venv/bin/python -c 'import torch' 2>/dev/null || "${pip[@]}" torch==2.13.0 ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
"${pip[@]}" -c constraints.txt -e '.[dev]' 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c 'import viewimag, robosuite, mujoco, h5py, torch' 2>/dev/null || { echo "setup: import check failed" >&2; exit 1; }
touch .venv/.setup-done
echo "setup: ready (.venv)"
if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 \
    && ! .venv/bin/python -c 'import sys, torch; sys.exit(not torch.cuda.is_available())' 2>/dev/null; then
  echo "setup: a GPU is visible (nvidia-smi) but the installed torch $(.venv/bin/python -c 'import torch; print(torch.__version__)') cannot use it:" \
       "everything will run on the CPU. Reinstall a CUDA build of torch 2.13.0 into .venv" \
       "(.venv/bin/pip install --force-reinstall torch==2.13.0 --index-url <your CUDA wheel index>)" >&2
fi
