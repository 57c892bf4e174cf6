"""Import every module of o3dtrack and say which failed; exit status 1 if any did.

Run by tools/python-floor.sh (and tests/test_python_floor.py) with the lowest Python the package
claims, in an environment with the required dependencies and Open3D only: a module that cannot
import on that Python (a standard module it does not have yet, syntax it cannot parse) fails
here. The modules built on another extra (the CNN's torch, a camera SDK, ...) import it at their
top, and are counted as skipped where it is missing.

Usage: python tools/import_every_module.py [ROOT]   (ROOT: the checkout, default: this one)
"""

import importlib
import pkgutil
import sys
import traceback
from pathlib import Path

#: The top-level modules of the extras other than Open3D's (pyproject.toml).
EXTRAS = {"torch", "safetensors", "spconv", "cumm", "pyrealsense2", "matplotlib", "serial",
          "yourdfpy", "trimesh", "collada", "rosbags"}


def main(root):
    sys.path.insert(0, str(root))
    import o3dtrack

    names = ["o3dtrack"] + [m.name for m in pkgutil.walk_packages(o3dtrack.__path__, "o3dtrack.")
                            if not m.name.endswith(".__main__")]  # that one runs the command
    failed, skipped = [], []
    for name in names:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if (exc.name or "").split(".")[0] in EXTRAS:
                skipped.append(name)
                continue
            failed.append(name)
            print(f"{name}: {type(exc).__name__}: {exc}", file=sys.stderr)
        except Exception:
            failed.append(name)
            print(f"{name}: {traceback.format_exc(limit=-1).strip().splitlines()[-1]}",
                  file=sys.stderr)
    version = ".".join(map(str, sys.version_info[:3]))
    print(f"Python {version}: {len(names) - len(failed) - len(skipped)} of {len(names)} modules "
          f"of o3dtrack imported, {len(skipped)} skipped (an extra is not installed), "
          f"{len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]))
