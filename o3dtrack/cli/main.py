"""The command group, and the one place where errors become a line on stderr and an exit status
(:mod:`.status` names them): an ``O3dTrackError`` (bad input) one line and status 1, a missing
dependency one line naming what to install and status 1, click's usage errors status 2, Ctrl-C
status 130, SIGTERM status 143, anything else (a bug) one line and status 70
(``O3DTRACK_DEBUG=1`` shows its traceback). What a command had written stays on disk."""

from __future__ import annotations

import os

import click

from o3dtrack.cli import status
from o3dtrack.errors import O3dTrackError
from o3dtrack.runtime.signals import interruption, stopped
from o3dtrack.runtime.version import VERSION

_SYSTEM_LIBRARIES = {"libusb-1.0": "libusb-1.0-0", "libEGL": "libegl1 libegl-mesa0",
                     "libGL": "libgl1 libgl1-mesa-dri"}


def missing_dependency(exc):
    """One line that says what to install for an ImportError."""
    if exc.name == "open3d":
        return ("Open3D is not installed: pip install 'o3dtrack[cpu]' (open3d-cpu, Linux x86-64) "
                "or 'o3dtrack[open3d]'")
    if exc.name == "torch":
        return ("the CNN needs torch: pip install 'o3dtrack[cnn]' (install the torch wheel you "
                "want first, e.g. the CPU one)")
    if exc.name == "rerun":
        return "the live view needs rerun-sdk: pip install 'o3dtrack[view]'"
    for library, package in _SYSTEM_LIBRARIES.items():
        if library in str(exc):
            return f"{exc} (on Debian/Ubuntu: sudo apt-get install {package})"
    return f"{exc} (a dependency is missing; see the README's set-up command)"


class O3dTrackGroup(click.Group):
    """A click group that maps the library's errors to one line and an exit status."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.ClickException, click.exceptions.Abort):
            raise
        except KeyboardInterrupt as exc:
            message, code = stopped(exc)
        except Exception as exc:
            # a signal can also come back as another error: an extension module's import
            # fails with it, compiled code returns it as its SystemError
            stop = interruption(exc)
            if stop is not None:
                message, code = stopped(stop)
            elif isinstance(exc, O3dTrackError):
                message, code = f"o3dtrack: error: {exc}", status.BAD_INPUT
            elif isinstance(exc, ImportError):
                message, code = f"o3dtrack: error: {missing_dependency(exc)}", status.BAD_INPUT
            elif os.environ.get("O3DTRACK_DEBUG"):
                raise
            else:
                message, code = status.internal_error(exc), status.INTERNAL
        click.echo(message, err=True)
        ctx.exit(code)


@click.group(cls=O3dTrackGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(VERSION, prog_name="o3dtrack")
@click.option("-q", "--quiet", is_flag=True,
              help="Leave out the progress bars and the notes on stderr (the steps, their "
                   "timings); the results, the lines about bad frames and the errors still show.")
@click.pass_context
def cli(ctx, quiet):
    """Track a 3-DOF robot arm's joint angles from RGB-D cameras (Open3D)."""
    ctx.ensure_object(dict)["quiet"] = quiet


def _register():
    from o3dtrack.cli import (
        bench,
        calibrate,
        cloud,
        convert,
        demo,
        evaluate,
        export_calib,
        export_urdf,
        info,
        monitor,
        plot,
        record,
        simulate,
        snapshot,
        track,
        train,
    )

    for module in (simulate, info, calibrate, cloud, train, track, snapshot, plot, evaluate,
                   bench, demo, export_urdf, record, monitor, convert):
        cli.add_command(module.command)
    cli.add_command(record.virtual_arm)
    cli.add_command(export_calib.command)


_register()
