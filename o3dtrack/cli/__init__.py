"""The ``o3dtrack`` command: one module per command, each parsing its options, calling the
library and writing what it returns. The group and the error mapping are in :mod:`.main`, the
options several commands share in :mod:`.options`.

:func:`main` is kept light: it takes over SIGTERM before the commands (and what they import)
load, so that Ctrl-C or SIGTERM at any point of a run, its start included, ends in one line and
its exit status. It also holds those signals while a compiled dependency imports, which an
interrupt would leave half made.
"""

import signal
import sys

from o3dtrack.errors import HeldImports, Terminated, stopped

__all__ = ["cli", "main"]

#: The compiled dependencies whose import a signal must not cut short (see :class:`HeldImports`).
COMPILED = ("open3d", "pyrealsense2", "torch", "spconv", "cumm")


def _terminate(signum, frame):
    raise Terminated()


def main():
    """Entry point of the ``o3dtrack`` script."""
    signal.signal(signal.SIGTERM, _terminate)
    HeldImports(COMPILED).install()
    status = None
    try:
        from o3dtrack.cli.main import cli

        cli(prog_name="o3dtrack")
    except KeyboardInterrupt as exc:  # while the commands loaded, before any could run
        message, status = stopped(exc)
        print(message, file=sys.stderr)
    finally:
        # the command has ended and said how; a signal now has nothing left to stop, and would
        # only print a traceback from the interpreter's shutdown
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.exit(status)


def __getattr__(name):
    if name == "cli":
        from o3dtrack.cli.main import cli

        return cli
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
