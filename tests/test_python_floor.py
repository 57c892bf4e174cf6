"""The lowest Python that pyproject.toml claims is one the package runs on: checked statically
here with vermin on any interpreter, and by importing every module on that Python itself where it
is on the machine (tools/python-floor.sh makes it an environment, .venv-floor)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10, as the package itself
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def claimed_floor():
    """(major, minor) of requires-python's ``>=X.Y``."""
    spec = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    assert spec.startswith(">="), spec
    major, minor = spec[2:].strip().split(".")[:2]
    return int(major), int(minor)


def test_the_floor_is_the_one_ruff_lints_for():
    """ruff's pyupgrade rules rewrite code to the newest syntax of its target: a target above the
    floor would let them bring in syntax the floor cannot parse."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    major, minor = claimed_floor()
    assert config["tool"]["ruff"]["target-version"] == f"py{major}{minor}"


def test_no_module_needs_a_newer_python_than_the_floor():
    """vermin reads every module and names the lowest Python each feature needs (syntax, standard
    modules and their members). ``tomllib`` is left out: arm/model.py imports it with ``tomli``,
    a dependency below 3.11, in its place, which the import test on the floor itself proves."""
    pytest.importorskip("vermin")
    major, minor = claimed_floor()
    result = subprocess.run(
        [sys.executable, "-c", "import sys, vermin; sys.exit(vermin.main())", "--no-tips",
         "--violations", "--no-config-file", f"--target={major}.{minor}-", "--exclude", "tomllib",
         "o3dtrack", "tools", "tests"],
        cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    # a violation found makes vermin say so on stdout whatever its exit status
    assert "requires" not in result.stdout, result.stdout


def _floor_interpreter():
    """The floor's interpreter with the package's dependencies, or the reason there is none."""
    major, minor = claimed_floor()
    candidates = [ROOT / ".venv-floor" / "bin" / "python", shutil.which(f"python{major}.{minor}")]
    for candidate in filter(None, candidates):
        try:
            probe = subprocess.run([str(candidate), "-c", "import sys, numpy, open3d; "
                                    "print(*sys.version_info[:2])"], capture_output=True,
                                   text=True, timeout=120)
        except OSError:
            continue
        if probe.returncode == 0 and probe.stdout.split() == [str(major), str(minor)]:
            return str(candidate), None
    return None, (f"no Python {major}.{minor} with numpy and Open3D here (tools/python-floor.sh "
                  "makes one in .venv-floor where that Python is on the machine)")


def test_every_module_imports_on_the_lowest_python_it_claims():
    python, why = _floor_interpreter()
    if python is None:
        pytest.skip(why)
    result = subprocess.run([python, str(ROOT / "tools" / "import_every_module.py"), str(ROOT)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert " 0 failed" in result.stdout, result.stdout
