"""``o3dtrack track``, and the tracking run it shares with ``o3dtrack monitor``."""

import json
from pathlib import Path

import click

from o3dtrack.cli.options import (
    arm_option,
    bar,
    calib_option,
    camera_rate,
    info,
    model_option,
    no_colour_note,
    on_terminal,
    output_option,
    prepare_output,
    topic_options,
)


def source_options(function):
    """The options of a tracking run's source and tracker (``track`` and ``monitor``)."""
    for option in reversed([
        click.argument("sources", metavar="SOURCE...", nargs=-1, required=True),
        calib_option(multiple=True, required=True,
                     help="The calibration of each SOURCE, in order (its background subtractor "
                          "beside it)."),
        model_option(),
        output_option(help="Output CSV, one row per frame, flushed as it goes (its columns: "
                           "docs/formats.md)."),
        click.option("--json-lines", is_flag=True,
                     help="Also write each row to stdout as a JSON object."),
        click.option("--max-frames", type=click.IntRange(min=1), help="Stop after N frames."),
        click.option("--size", type=click.Choice(["640x480", "848x480"]), default="640x480",
                     show_default=True, help="Depth mode of a live camera."),
        click.option("--fps", type=click.FloatRange(min=6, max=90), default=30.0,
                     show_default=True,
                     help="Frame rate of a live camera (a whole number its depth mode offers)."),
        click.option("--queue", type=click.IntRange(min=1),
                     help="Frames a live camera holds while the tracker is busy: a slow frame "
                          "delays the next ones by up to this many intervals instead of dropping "
                          "them; 1 keeps only the newest [default: 4, 44 ms at 90 FPS]."),
        click.option("--cnn-backend", type=click.Choice(["native", "spconv"]), default="native",
                     show_default=True,
                     help="Sparse layers for a CNN model: o3dtrack's own or spconv's."),
        click.option("--rate", type=click.FloatRange(min=5), default=25.0, show_default=True,
                     help="Polls per second of a robot on its serial port (--robot PORT)."),
        click.option("--view", metavar="spawn|FILE.rrd",
                     help="A live 3D view in the Rerun viewer (the 'view' extra): 'spawn' starts "
                          "the viewer and streams each frame's cloud, skeleton, angles, status "
                          "and alarms to it; FILE.rrd writes them for `rerun FILE.rrd` to open "
                          "later. It shows the estimates as they come, before any offline "
                          "smoothing."),
        topic_options,
        arm_option,
    ]):
        function = option(function)
    return function


def view_target(view):
    """``--view`` checked before the model loads: :data:`~o3dtrack.report.live_view.SPAWN`, or
    the ``.rrd`` file to write, ready to be written; None without the option."""
    from o3dtrack.report.live_view import SPAWN

    if view is None:
        return view
    import rerun  # noqa: F401  (without the 'view' extra, say so before the model loads)

    if view == SPAWN:
        return view
    path = Path(view)
    if path.suffix != ".rrd":
        raise click.BadParameter(f"expected 'spawn' or a file ending in .rrd, got {view}",
                                 param_hint="--view")
    return prepare_output(path)


def source_rate(sources, fps):
    """``--fps`` as the sources take it: a RealSense camera's a whole number (checked before
    the model loads)."""
    return camera_rate(fps) if any(str(s).startswith("realsense") for s in sources) else fps


def load_tracker(model, calibs, arm, cnn_backend, smooth):
    """The fitted model and its tracker on the calibrated camera, or on several cameras fused
    (``o3dtrack.tracking.trackers.tracker_for``)."""
    from o3dtrack.tracking.models import load_model
    from o3dtrack.tracking.trackers import tracker_for
    from o3dtrack.vision.camera import Camera

    fitted = load_model(model, arm)
    cameras = [Camera.load(calib, arm) for calib in calibs]
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise click.BadParameter(f"two calibrations name the same camera ({', '.join(names)})",
                                 param_hint="--calib")
    tracker = tracker_for(fitted, cameras, cnn_backend=cnn_backend)
    if smooth in ("offline", "online") and fitted.smoother_ is None:
        raise click.ClickException(f"{model} has no Kalman smoother (kalman.json); retrain it or "
                                   "use --smooth none")
    return fitted, tracker


def run_tracking(stack, sources, fitted, tracker, output, *, smooth, json_lines, max_frames, size,
                 fps, queue=None, monitor=None, snapshots=None, every=30, on_event=None, stop=None,
                 resume=False, topics=None, view=None):
    """Open the sources (several: matched in time, ``o3dtrack.io.matching.MatchedSources``) and
    track them into ``output`` (``o3dtrack.tracking.loop.track_source``), with a progress bar (a
    rate line for a live camera) and bad frames told on stderr. ``topics``: a ROS bag's
    (depth topic, colour topic), None for realsense-ros's own. ``view``: where a live 3D view
    goes (``o3dtrack.report.live_view.RerunView``), None for none."""
    from o3dtrack.io.matching import source_for
    from o3dtrack.io.sources import Source, open_source
    from o3dtrack.report.live_view import RerunView
    from o3dtrack.report.snapshots import SnapshotWriter
    from o3dtrack.tracking.loop import track_source

    width, height = (int(v) for v in size.split("x"))
    depth_topic, color_topic = topics or (None, None)
    # a source may come opened (the virtual rig's cameras)
    opened = [s if isinstance(s, Source) else
              stack.enter_context(open_source(s, width=width, height=height, fps=fps, queue=queue,
                                              depth_topic=depth_topic, color_topic=color_topic))
              for s in sources]
    for source in opened:
        no_colour_note(source)
    src = source_for(opened)
    total = src.length if max_frames is None or src.length is None else min(src.length, max_frames)
    progress_bar = stack.enter_context(bar(Path(str(sources[0])).name or "track", total,
                                           disable=src.live))
    writer = None
    if snapshots is not None:
        writer = stack.enter_context(SnapshotWriter(
            snapshots, tracker.arm, every=every,
            recording=opened[0].recording if len(opened) == 1 else None))
    sinks = [s for s in (writer, None if view is None else
                         stack.enter_context(RerunView(view, tracker.arm))) if s is not None]
    hooks = [h for h in (on_event, *(getattr(s, "event", None) for s in sinks)) if h is not None]

    def on_frame(*frame):
        for sink in sinks:
            sink(*frame)

    def event(item):
        for hook in hooks:
            hook(item)

    def progress(done, rate):
        progress_bar.update(1)
        if src.live and done % 30 == 0 and on_terminal():
            click.echo(f"\rtrack: {done} frames, {rate:.1f} FPS", err=True, nl=False)

    run = track_source(
        src, tracker, output, smoother=fitted.smoother_, smooth=smooth, max_frames=max_frames,
        monitor=monitor, on_row=(lambda row: click.echo(json.dumps(row))) if json_lines else None,
        on_event=event if hooks else None, on_frame=on_frame if sinks else None,
        on_bad_frame=lambda bad: click.echo(f"o3dtrack: frame {bad.index}: {bad.reason}", err=True),
        progress=progress, stop=stop, keep=False, resume=resume)
    if len(opened) > 1:
        progress_bar.close()
        info(f"o3dtrack: {src.report.describe(tracker.names)}")
    return run


def summarise(run, output, *, err, sources=()):
    """The run's last lines: why it ended early, if it did, and its rows per status. A source
    that gave no frame at all is an error (a .bag with no depth stream opens and yields
    nothing), not an empty file without a word."""
    if not run.rows:
        from o3dtrack.errors import RecordingError

        why = f" ({run.ended})" if run.ended else ""
        raise RecordingError(f"{' + '.join(map(str, sources)) or 'the source'}: no frame in it"
                             f"{why}; {output} holds only its header")
    if run.complete:
        click.echo(f"o3dtrack: nothing to resume: {output} holds every frame already", err=True)
        return
    if run.ended:
        click.echo(f"o3dtrack: {run.ended}; the {run.rows} rows before it are in {output}",
                   err=True)
    summary = ", ".join(f"{k} {v}" for k, v in run.counts.items())
    click.echo(f"{output}: {run.rows} frames ({summary}), {run.fps:.1f} FPS, smoothing "
               f"{run.mode}", err=err)


@click.command("track")
@source_options
@click.option("--smooth", type=click.Choice(["auto", "offline", "online", "none"]), default="auto",
              show_default=True,
              help="Kalman smoothing: offline for recordings (rows are written filtered, then the "
                   "file is replaced by the smoothed run at the end), online for live cameras.")
@click.option("--snapshots", type=click.Path(file_okay=False, path_type=Path),
              help="Folder for PNG snapshots: the cloud in the robot frame and the fitted skeleton.")
@click.option("--every", type=click.IntRange(min=1), default=30, show_default=True,
              help="Snapshot every N-th frame.")
@click.option("--robot",
              help="Log the robot's reported state beside each row (robot_alpha0_deg ...): a "
                   "robot_state.csv on the frames' clock, or the uArm's serial port, polled as "
                   "the frames come. `o3dtrack monitor` also judges the difference.")
@click.option("--resume", is_flag=True,
              help="Go on from the rows an interrupted run left in the output CSV (a recording "
                   "only): its frames are not tracked again, the new rows follow its last whole "
                   "one.")
def command(sources, calib, model, output, json_lines, max_frames, size, fps, queue, cnn_backend,
            rate, depth_topic, color_topic, view, arm, smooth, snapshots, every, robot, resume):
    """Track the arm in SOURCE and write its joint angles to a CSV, one row per frame.

    SOURCE is a recording folder; a RealSense .bag (ROS1) or .db3 (ROS2) file; a realsense-ros
    bag (.bag, .db3, .mcap or a ROS2 bag folder; --depth-topic and --color-topic pick its
    topics); or realsense[:SERIAL] for a live camera. A frame that cannot be read or holds no
    arm is a row with a status; the stream goes on. Ctrl-C stops; every row written stays.

    Several SOURCEs, each with its --calib, are one observer: their frames are matched to the
    first's times (within half its frame interval), their arm clouds merged in the robot frame
    and tracked as one; a `cameras` column names the cameras in each row.

    The CSV's columns are on the docs' file formats page (docs/formats.md).
    """
    from contextlib import ExitStack

    from o3dtrack.cli.options import check_pairs
    from o3dtrack.tracking.monitor import RobotColumns, open_robot

    check_pairs(sources, calib, "source")
    if resume and any(str(s).startswith("realsense") for s in sources):
        raise click.BadParameter("a live camera's frames cannot be tracked again: resume a "
                                 "recording", param_hint="--resume")
    if resume and robot is not None:
        raise click.BadParameter("the robot's columns of the frames before are gone with the "
                                 "robot's past state: resume without --robot",
                                 param_hint="--resume")
    if snapshots is not None:
        prepare_output(snapshots, folder=True)
    view = view_target(view)
    fps = source_rate(sources, fps)
    fitted, tracker = load_tracker(model, calib, arm, cnn_backend, smooth)
    with ExitStack() as stack:
        columns = None if robot is None else RobotColumns(open_robot(robot, rate_hz=rate,
                                                                     stack=stack))
        run = run_tracking(stack, sources, fitted, tracker, output, smooth=smooth,
                           json_lines=json_lines, max_frames=max_frames, size=size, fps=fps,
                           queue=queue, monitor=columns, snapshots=snapshots, every=every,
                           resume=resume, topics=(depth_topic, color_topic), view=view)
    summarise(run, output, err=json_lines, sources=sources)
