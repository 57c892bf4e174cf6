"""The installed package's version, as ``pyproject.toml`` gives it (semantic versioning)."""

from importlib.metadata import PackageNotFoundError, version

try:
    VERSION = version("o3dtrack")
except PackageNotFoundError:  # run from a source tree that was never installed
    VERSION = "0+unknown"
