"""The exit statuses of every ``o3dtrack`` command, one name each; the docs' command-line page
lists them. The numbers follow the conventions scripts already test for: click's 2 for a usage
error, BSD sysexits' ``EX_SOFTWARE`` (70) for a bug, and 128 + the signal's number for a run
that a signal stopped."""

#: The command did what it was asked.
OK = 0
#: Bad input: a file missing or malformed, a value out of range, a missing dependency.
BAD_INPUT = 1
#: The command line itself is wrong: an unknown option, a missing or malformed value (click's).
USAGE = 2
#: ``monitor --exit-on-alarm`` stopped at its first alarm.
ALARM = 3
#: An internal error: a bug in o3dtrack or in a library under it (``EX_SOFTWARE``).
INTERNAL = 70
#: Ctrl-C (SIGINT).
INTERRUPTED = 130
#: SIGTERM.
TERMINATED = 143


def internal_error(exc):
    """The one line a bug ends with (its status: :data:`INTERNAL`)."""
    return (f"o3dtrack: internal error: {type(exc).__name__}: {exc} (rerun with O3DTRACK_DEBUG=1 "
            "for the traceback, and please report it)")
