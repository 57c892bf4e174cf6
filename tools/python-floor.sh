#!/usr/bin/env bash
# Check the lowest Python that pyproject.toml claims (requires-python) on that Python itself:
# a virtual environment of its own in .venv-floor with the package, its required dependencies
# and Open3D (the `cpu` or `open3d` extra, as tools/setup.sh picks), then every module of
# o3dtrack imported (tools/import_every_module.py). tests/test_python_floor.py runs the import
# again with .venv-floor where it exists.
# Usage: tools/python-floor.sh
# Environment: PYTHON_FLOOR (the interpreter; default: pythonX.Y of requires-python on PATH, or
# pyenv's), O3DTRACK_OPEN3D=cpu|full as for tools/setup.sh.
# Exits 0 without a check, saying so, where that interpreter is not on this machine.
set -euo pipefail
cd "$(dirname "$0")/.."

floor=$(sed -n 's/^requires-python *= *">= *\([0-9]*\.[0-9]*\)".*/\1/p' pyproject.toml)
[ -n "$floor" ] || { echo "python-floor: no requires-python = \">=X.Y\" in pyproject.toml" >&2; exit 1; }

runs() { [ -n "$1" ] && "$1" -c "import sys; sys.exit(sys.version_info[:2] != tuple(map(int, '$floor'.split('.'))))" 2>/dev/null; }
python=${PYTHON_FLOOR:-}
if [ -z "$python" ]; then
    candidates=("$(command -v "python$floor" || true)")
    if command -v pyenv >/dev/null 2>&1; then
        for found in "$(pyenv root)/versions/$floor".*/bin/"python$floor"; do candidates+=("$found"); done
    fi
    for candidate in "${candidates[@]}"; do
        if runs "$candidate"; then python=$candidate; break; fi
    done
fi
if ! runs "$python"; then
    echo "python-floor: no Python $floor on this machine: the floor is not checked here" >&2
    exit 0
fi

flavour=${O3DTRACK_OPEN3D:-}
if [ -z "$flavour" ]; then
    if [ "$(uname -s)-$(uname -m)" = "Linux-x86_64" ]; then flavour=cpu; else flavour=full; fi
fi
[ "$flavour" = full ] && open3d_extra="open3d" || open3d_extra="cpu"

[ -x .venv-floor/bin/python ] || "$python" -m venv .venv-floor
.venv-floor/bin/python -m pip install -q --upgrade pip
.venv-floor/bin/python -m pip install -q -c .ci/constraints.txt -e ".[${open3d_extra}]"
.venv-floor/bin/python tools/import_every_module.py
