"""The ``o3dtrack`` command: one module per command, each parsing its options, calling the
library and writing what it returns. The group and the error mapping are in :mod:`.main`, the
options several commands share in :mod:`.options`.

:func:`main` is kept light: it takes over SIGTERM before the commands (and what they import)
load, so that Ctrl-C or SIGTERM at any point of a run, its start included, ends in one line and
its exit status. It also holds those signals while a compiled dependency imports, which an
interrupt would leave half made, and delivers again one that Python dropped where it could not
raise it.
"""

import os
import signal
import sys

from o3dtrack.cli.status import INTERNAL, internal_error
from o3dtrack.runtime.signals import HeldImports, InterruptsKept, Terminated, interruption, stopped

__all__ = ["cli", "main"]

#: The compiled dependencies whose import a signal must not cut short (see :class:`HeldImports`).
#: OpenCV's loader also runs a config file with a bare ``except: pass``, which would swallow a
#: Ctrl-C that landed in it (the command ran on).
COMPILED = ("open3d", "pyrealsense2", "torch", "spconv", "cumm", "cv2")


def _terminate(signum, frame):
    raise Terminated()


def _run():
    """Run the command line; its exit status. Click's own handling of usage errors, but not of
    an interrupt: standalone, click makes a Ctrl-C that lands as it parses the options its own
    "Aborted!" and status 1, where this raises it for :func:`main` to end the run as any other."""
    import click

    from o3dtrack.cli.main import cli

    try:
        status = cli.main(prog_name="o3dtrack", standalone_mode=False)
    except click.exceptions.Abort as exc:
        if isinstance(exc.__cause__, KeyboardInterrupt):
            raise exc.__cause__ from None
        click.echo("Aborted!", err=True)
        return 1
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    return status if isinstance(status, int) else None


def main():
    """Entry point of the ``o3dtrack`` script."""
    signal.signal(signal.SIGTERM, _terminate)
    InterruptsKept.install()
    HeldImports(COMPILED).install()
    status = None
    try:
        status = _run()
    except (KeyboardInterrupt, Exception) as exc:
        # an interrupt while the commands loaded or outside any command; one that lands in code
        # Python runs for a class statement (__set_name__) or a compiled module comes out as that
        # code's error, with the interrupt as its cause
        stop = interruption(exc)
        if stop is not None:
            message, status = stopped(stop)
        elif os.environ.get("O3DTRACK_DEBUG"):
            raise
        else:  # a bug outside any command: one line too
            message, status = internal_error(exc), INTERNAL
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
