"""Where a measurement was made: the command, the code's commit, the date and the machine. Every
results page starts with it, so that a reader can tell which figures still hold."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

from o3dtrack.runtime.version import VERSION


def _git(*args, cwd):
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def commit(path=None):
    """The commit of the checkout the code runs from (``+changes`` where its tracked files
    differ from it), or None outside a git checkout."""
    cwd = Path(path or __file__).resolve().parent
    head = _git("rev-parse", "--short=10", "HEAD", cwd=cwd)
    if head is None:
        return None
    changed = _git("status", "--porcelain", "--untracked-files=no", cwd=cwd)
    return head + ("+changes" if changed else "")


def cpu_model():
    """The CPU's model name (Linux: /proc/cpuinfo), or what the platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(command=None):
    """What a results page's header says of a measurement.

    Parameters
    ----------
    command : str, optional
        The command that measured (default: this process's command line).

    Returns
    -------
    dict
        ``command``, ``commit``, ``version``, ``date`` (UTC, ISO 8601), ``cores`` (usable by
        this process), ``cpu``, ``python``, ``platform``.
    """
    if command is None:
        command = " ".join(["o3dtrack", *sys.argv[1:]]) if sys.argv else "o3dtrack"
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"command": command, "commit": commit(), "version": VERSION,
            "date": datetime.now(timezone.utc).replace(microsecond=0).isoformat(),
            "cores": usable, "cpu": cpu_model(), "python": platform.python_version(),
            "platform": f"{platform.system()} {platform.machine()}"}
