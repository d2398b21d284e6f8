#!/usr/bin/env bash
# Set up partgraph in ./.venv on a fresh machine: the system library open3d needs,
# a virtual environment, torch (CPU build here; pinned so pip never resolves a
# multi-GB CUDA build on a CPU machine), then the package with its test extras and the
# image extra (torchvision's ResNet-18, so the image-abstraction tests run).
# Idempotent: a second run only re-installs when pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
TORCH_VERSION=2.13.0

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "[setup] installing libusb-1.0-0 (needed by open3d)"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi

stamp="$VENV/.partgraph-installed"
want="$(sha1sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "[setup] installing torch==$TORCH_VERSION and partgraph[dev,image] into $VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q "torch==$TORCH_VERSION"
    "$VENV/bin/python" -m pip install -q -e ".[dev,image]"
    echo "$want" > "$stamp"
fi
"$VENV/bin/python" -c "import open3d, torch, partgraph; print('[setup] ok: torch', torch.__version__, '| open3d', open3d.__version__, '| partgraph', partgraph.__version__)"
"$VENV/bin/python" -c "from partgraph_model.network.image_encoder import ImageEncoder; ImageEncoder(8); print('[setup] ok: image encoder (torchvision ResNet-18)')"
