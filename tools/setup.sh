#!/usr/bin/env bash
# Set up o3dtrack on Debian/Ubuntu (Python >= 3.10): the system libraries Open3D needs, a virtual
# environment in .venv and the package in it, with what `o3dtrack demo` needs (torch for the CNN,
# matplotlib for plots, pyrealsense2 for .db3 files and cameras, yourdfpy for URDF arms,
# pyserial for the uArm's serial port, rosbags for ROS bags).
# Usage: tools/setup.sh [--test]
#   --test    also install the test tools, the import linter and the docs builder
# Environment: PYTHON (default python3), O3DTRACK_OPEN3D=cpu|full (default: cpu on Linux x86-64).
set -euo pipefail
cd "$(dirname "$0")/.."

system_packages=(libusb-1.0-0 libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri)
extras=""
[ "${1:-}" = "--test" ] && extras=",test,docs"

if command -v dpkg-query >/dev/null 2>&1; then
    missing=()
    for p in "${system_packages[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
    done
    if [ ${#missing[@]} -gt 0 ]; then
        if [ "$(id -u)" = 0 ]; then sudo=""; elif sudo -n true 2>/dev/null; then sudo="sudo"; else
            echo "o3dtrack setup: Open3D needs these system packages; install them and rerun:" >&2
            echo "    sudo apt-get install -y ${missing[*]}" >&2
            exit 1
        fi
        echo "o3dtrack setup: installing ${missing[*]}" >&2
        $sudo apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
    fi
else
    echo "o3dtrack setup: not a Debian system; make sure libusb-1.0, EGL and Mesa GL are installed" >&2
fi

python=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$python" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip

flavour=${O3DTRACK_OPEN3D:-}
if [ -z "$flavour" ]; then
    if [ "$(uname -s)-$(uname -m)" = "Linux-x86_64" ]; then flavour=cpu; else flavour=full; fi
fi
[ "$flavour" = full ] && open3d_extra="open3d" || open3d_extra="cpu"
# pyrealsense2 has wheels for Linux x86-64 (and Windows); elsewhere build librealsense yourself
camera_extra=""
[ "$(uname -s)-$(uname -m)" = "Linux-x86_64" ] && camera_extra=",camera"
# torch first, as the constraints pin it (on this project's machines, a CPU wheel), so that
# nothing installed after it pulls another build; an installed torch is kept
.venv/bin/python -c "import torch" 2>/dev/null \
    || .venv/bin/python -m pip install -q -c .ci/constraints.txt torch
.venv/bin/python -m pip install -q -c .ci/constraints.txt \
    -e ".[${open3d_extra},cnn,plots,urdf,robot,ros,view${camera_extra}${extras}]"
.venv/bin/o3dtrack --version
