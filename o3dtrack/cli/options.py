"""Options and helpers that several commands share."""

from __future__ import annotations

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


def output_option(*, folder=False, required=True, help=None):
    return click.option("-o", "--output", required=required, help=help,
                        type=click.Path(dir_okay=folder, file_okay=not folder, path_type=Path))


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


def bar(desc, total=None, unit="frame", **kwargs):
    """A progress bar on stderr."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, **kwargs)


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
