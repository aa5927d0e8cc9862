#!/usr/bin/env bash
# One-command set-up on Debian 12 / Python 3.11, no GPU needed:
#   1. the system packages the wheels need (open3d: libusb-1.0-0, libgomp1);
#   2. a virtual environment in .venv with drivepose (editable), every built-in plugin's dependencies and the tests.
# torch + torchvision are installed first, pinned to the pair on local disk, so no later requirement pulls another
# multi-GB build (torchvision is needed by the lpips metric).
# Set DRIVEPOSE_TORCH to pick another torch/torchvision spec (e.g. a CUDA build on a GPU machine).
set -euo pipefail
cd "$(dirname "$0")/.."

SYSTEM_PACKAGES=(libusb-1.0-0 libgomp1)
missing=()
for p in "${SYSTEM_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "installing system packages: ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
  else
    echo "warning: no apt-get; install these system packages yourself: ${missing[*]}" >&2
  fi
fi

PYTHON=${PYTHON:-python3}
"$PYTHON" -c 'import sys; assert sys.version_info >= (3, 11), "drivepose needs Python >= 3.11"'
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/pip install -q ${DRIVEPOSE_TORCH:-torch==2.14.1 torchvision==0.29.1}
.venv/bin/pip install -q -e ".[all,test]"
.venv/bin/python -c "import drivepose, open3d, pycolmap, torch; print('drivepose', drivepose.__version__, 'ready; torch', torch.__version__)"
