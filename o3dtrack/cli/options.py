"""Options and helpers that several commands share."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import click

from o3dtrack.arm.loader import load_arm


def _load_arm(ctx, param, value):

    return load_arm(value)


#: ``--arm FILE.toml|FILE.urdf``: the command receives the loaded ``ArmModel`` (the bundled uArm
#: by default).
arm_option = click.option(
    "--arm", type=click.Path(dir_okay=False, exists=True, path_type=Path), callback=_load_arm,
    help="Arm description: a TOML, or a URDF whose links have meshes (see `export-urdf`) "
         "[default: the bundled uArm Swift Pro].")

#: ``--thresholds auto|error|tail``: what the monitor's default thresholds are a multiple of
#: (``o3dtrack.tracking.monitor.Thresholds.for_model``'s ``measure``).
thresholds_option = click.option(
    "--thresholds", "thresholds", type=click.Choice(["auto", "sequential", "error", "tail"]),
    default="auto", show_default=True,
    help="The alarm's rule. sequential: each frame's difference weighed against the error the "
         "model makes at that pose and fit residual on frames it was not fitted on, the evidence "
         "of a slip added up over the frames (--nats). error or tail: fixed thresholds at a "
         "multiple (--factor) of the model's mean angle error, or of the 99th percentile of the "
         "divergence its estimate kept under over its training run. auto: sequential where the "
         "model learned its held-out errors (models trained by o3dtrack 0.4 and later), else "
         "the tail for a CNN that measured one, else the mean error.")

nats_option = click.option(
    "--nats", type=click.FloatRange(min=0, min_open=True), default=None,
    help="The sequential test's sensitivity: the evidence (natural log of the likelihood ratio "
         "of a slip against none) that alarms; lower alarms sooner and falsely more often "
         "[default: 40, chosen on the curve `bench alarms` measures].")

fault_deg_option = click.option(
    "--fault-deg", type=click.FloatRange(min=0, min_open=True), default=None,
    help="The smallest slip in a joint the sequential test looks for, degrees [default: 2].")


def calib_option(*, multiple=False, required=True, help=None):
    """``--calib FILE``: a camera's calibration, its background subtractor beside it."""
    return click.option(
        "--calib", "calib", multiple=multiple, required=required,
        type=click.Path(dir_okay=False, path_type=Path),
        help=help or ("Calibration of each recording, in order." if multiple else
                      "The camera's calibration (its background subtractor beside it)."))


def model_option(*, multiple=False, required=True, help=None):
    """``--model DIR``: a model directory (``train graph`` or ``train cnn``)."""
    return click.option(
        "--model", "model", multiple=multiple, required=required,
        type=click.Path(file_okay=False, path_type=Path),
        help=help or "A model directory: graph (train graph) or CNN (train cnn).")


def prepare_output(path, *, folder=False):
    """Make ``path`` ready to be written, or say in one line why it cannot be.

    Every command's output goes through here before the command loads anything, so that a
    wrong path fails at once and alike everywhere: the missing folders above the output are
    created (a folder output itself is created when the command first writes into it, so that a
    run refused before that leaves nothing behind), and an output that is a folder where a file
    is wanted, or the reverse, or lies under a file or in a folder this user cannot write, is
    refused.

    Parameters
    ----------
    path : Path
    folder : bool or None
        The output is a folder (a recording, a model directory, plots), else a file; None:
        either (the command tells by its name).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    OutputError
    """
    from o3dtrack.errors import OutputError

    path = Path(path)
    try:
        if folder is None:  # a folder or a file, whichever the command makes of its name
            pass
        elif folder and path.exists() and not path.is_dir():
            raise OutputError(f"{path} is a file; the output here is a folder")
        if folder is False and path.is_dir():
            raise OutputError(f"{path} is a folder; the output here is a file (give its name)")
        above = path.parent
        existing = next(p for p in (above, *above.parents) if p.exists())
        if not existing.is_dir():
            raise OutputError(f"{path}: {existing} is a file, not a folder")
        if not os.access(existing, os.W_OK | os.X_OK):
            raise OutputError(f"{path}: cannot write in {existing} (permission denied)")
        if path.exists() and not os.access(path, os.W_OK):
            raise OutputError(f"{path}: cannot write it (permission denied)")
        above.mkdir(parents=True, exist_ok=True)
    except OutputError:
        raise
    except OSError as exc:  # a folder above that cannot be read or made
        raise OutputError(f"{path}: cannot be written ({exc.strerror or exc})") from None
    return path


class OutputOption(click.Option):
    """The ``-o/--output`` that :func:`output_option` makes: one class, so that a test can tell
    every command's output goes through :func:`prepare_output`."""


class _Hidden(click.Argument):
    """A positional argument that the usage line does not show (an old form still taken)."""

    def get_usage_pieces(self, ctx):
        return []


def output_option(*, folder=False, required=True, help=None, default=None, positional=False):
    """``-o/--output PATH``: where the command writes, made ready by :func:`prepare_output` when
    the command starts, before it loads anything.

    Parameters
    ----------
    folder : bool
        The output is a folder, else a file.
    required : bool
    help : str
    default : Path, optional
    positional : bool
        Also take the output as the command's positional argument, as these commands used to,
        with a one-line note on stderr that the form goes in the next release: scripts written
        for it keep running meanwhile.
    """
    if positional and required:  # click checks it only where the old form is not taken
        help = f"{help}  [required]"
    option = click.option("-o", "--output", cls=OutputOption, default=default, help=help,
                          required=required and not positional,
                          show_default=default is not None,
                          metavar="PATH" if folder is None else "DIR" if folder else "FILE",
                          type=click.Path(path_type=Path))

    def decorate(function):
        @functools.wraps(function)
        def command(*args, **kwargs):
            output = kwargs["output"]
            if positional:
                old = kwargs.pop("positional_output")
                if old is not None and output is not None:
                    raise click.UsageError("give the output once, as -o/--output")
                if old is not None:
                    click.echo(f"o3dtrack: note: the output as a positional argument is "
                               f"deprecated and goes in the next release: use -o {old}", err=True)
                    output = old
                if output is None and required:
                    raise click.UsageError("Missing option '-o' / '--output'.")
            if output is not None:
                output = prepare_output(output, folder=folder)
            kwargs["output"] = output
            return function(*args, **kwargs)

        command = option(command)
        if positional:
            command = click.argument("positional_output", cls=_Hidden, required=False,
                                     type=click.Path(path_type=Path))(command)
        return command
    return decorate


class Triple(click.ParamType):
    """Three comma-separated numbers, such as a pose B,L,R in degrees."""

    name = "B,L,R"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            values = tuple(float(v) for v in str(value).split(","))
        except ValueError:
            self.fail(f"expected 3 comma-separated numbers, got {value!r}", param, ctx)
        if len(values) != 3:
            self.fail(f"expected 3 comma-separated numbers, got {len(values)}", param, ctx)
        return values


POSE = Triple()


def pose_option(help):
    return click.option("--pose", "poses", multiple=True, type=POSE, help=help)


def size_option(default, help):
    """``--size WxH``: the command receives (width, height)."""

    def parse(ctx, param, value):
        try:
            width, height = (int(v) for v in value.lower().split("x"))
        except ValueError:
            raise click.BadParameter(f"expected WxH, got {value!r}") from None
        return width, height

    return click.option("--size", default=default, show_default=True, callback=parse, help=help)


def check_pairs(paths, calibs, what="recording"):
    """One --calib per recording, or a usage error."""
    if len(calibs) != len(paths):
        raise click.BadParameter(f"give one --calib per {what} ({len(paths)} {what}s, "
                                 f"{len(calibs)} calibrations)", param_hint="--calib")


def quiet():
    """Whether the command runs under ``o3dtrack --quiet``."""
    ctx = click.get_current_context(silent=True)
    settings = None if ctx is None else ctx.find_root().obj
    return isinstance(settings, dict) and bool(settings.get("quiet"))


def info(line):
    """A note on stderr (what a step did, how long it took), none under ``--quiet``. Written
    through tqdm, so that a progress bar on the terminal is drawn again below it."""
    if quiet():
        return
    from tqdm import tqdm

    tqdm.write(line, file=sys.stderr)


def bar(desc, total=None, unit="frame", *, disable=False, **kwargs):
    """A progress bar on stderr: drawn only on a terminal (a log file gets no carriage
    returns), and never under ``--quiet`` or with ``disable``."""
    from tqdm import tqdm

    # tqdm's disable=None: off where its file is not a terminal
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr,
                disable=True if disable or quiet() else None, **kwargs)


def on_terminal():
    """Whether stderr is a terminal and progress may be drawn there (not under ``--quiet``)."""
    return not quiet() and sys.stderr.isatty()


def camera_rate(fps):
    """``--fps`` as a RealSense camera takes it: a whole number of frames per second."""
    if not float(fps).is_integer():
        raise click.BadParameter(f"a RealSense camera runs at a whole number of frames per "
                                 f"second (6, 15, 30, 60, 90), got {fps:g}", param_hint="--fps")
    return int(fps)


class StepBars:
    """A ``progress(description, done, total)`` callback with a bar per step: a step's first
    report opens its bar and closes the one before. Use it as a context manager, so that the
    last bar closes too."""

    def __init__(self, prefix):
        self.prefix, self.bars = prefix, {}

    def __call__(self, description, done, total):
        if description not in self.bars:
            for other in self.bars.values():
                other.close()
            self.bars[description] = bar(f"{self.prefix}: {description}", total)
        current = self.bars[description]
        current.update(done - current.n)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for b in self.bars.values():
            b.close()


def updater(progress_bar):
    """A ``progress(done, ...)`` callback that sets the bar to ``done``."""

    def update(done, *_):
        progress_bar.update(done - progress_bar.n)
    return update


def clouds_with_bar(recording, camera, label):
    """The recording's arm clouds and angles, with a progress bar."""
    from o3dtrack.tracking.training import clouds_from_recording

    with bar(f"{label}: clouds of {recording.path.name}", len(recording)) as b:
        return clouds_from_recording(recording, camera, progress=updater(b))


def topic_options(function):
    """``--depth-topic`` and ``--color-topic``: a ROS bag's image topics."""
    function = click.option(
        "--color-topic", metavar="TOPIC",
        help="A ROS bag's colour topic (sensor_msgs Image or CompressedImage) [default: "
             "realsense-ros's color/image_raw, found by name].")(function)
    return click.option(
        "--depth-topic", metavar="TOPIC",
        help="A ROS bag's depth topic (sensor_msgs Image 16UC1 or 32FC1, or compressedDepth) "
             "[default: realsense-ros's aligned_depth_to_color/image_raw, else "
             "depth/image_rect_raw, found by name].")(function)


def no_colour_note(source):
    """A note where a bag gave no colour topic: its frames are black, and the background
    subtractor, which learns grey levels as well as depth, sees none."""
    if getattr(source, "color_topic", "") is None:
        info(f"{source.name}: no colour topic found: the frames get black colour (pick one with "
             "--color-topic)")
