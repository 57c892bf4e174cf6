"""``o3dtrack track``."""

import json
from pathlib import Path

import click

from o3dtrack.cli.options import arm_option, bar, calib_option, model_option, output_option


@click.command("track")
@click.argument("source")
@calib_option()
@model_option()
@output_option(help="Output CSV (SPEC), one row per frame, flushed as it goes.")
@click.option("--smooth", type=click.Choice(["auto", "offline", "online", "none"]), default="auto",
              show_default=True,
              help="Kalman smoothing: offline for recordings (rows are written filtered, then the "
                   "file is replaced by the smoothed run at the end), online for live cameras.")
@click.option("--json-lines", is_flag=True, help="Also write each row to stdout as a JSON object.")
@click.option("--snapshots", type=click.Path(file_okay=False, path_type=Path),
              help="Folder for PNG snapshots: the cloud in the robot frame and the fitted skeleton.")
@click.option("--every", type=click.IntRange(min=1), default=30, show_default=True,
              help="Snapshot every N-th frame.")
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop after N frames.")
@click.option("--size", type=click.Choice(["640x480", "848x480"]), default="640x480",
              show_default=True, help="Depth mode of a live camera.")
@click.option("--fps", type=click.IntRange(min=6, max=90), default=30, show_default=True,
              help="Frame rate of a live camera.")
@click.option("--cnn-backend", type=click.Choice(["native", "spconv"]), default="native",
              show_default=True, help="Sparse layers for a CNN model: o3dtrack's own or spconv's.")
@arm_option
def command(source, calib, model, output, smooth, json_lines, snapshots, every, max_frames, size,
            fps, cnn_backend, arm):
    """Track the arm in SOURCE and write the SPEC CSV.

    SOURCE is a recording folder, a RealSense .bag (ROS1) or .db3 (ROS2) file, or
    realsense[:SERIAL] for a live camera. A frame that cannot be read or holds no arm is a row with
    a status; the stream goes on. Ctrl-C stops; every row written stays.
    """
    from contextlib import ExitStack

    from o3dtrack.io.sources import open_source
    from o3dtrack.models import load_model
    from o3dtrack.pipeline import Camera, make_tracker
    from o3dtrack.render import SnapshotWriter
    from o3dtrack.tracking import track_source

    fitted = load_model(model, arm)
    tracker = make_tracker(fitted, Camera.load(calib, arm), cnn_backend=cnn_backend)
    if smooth in ("offline", "online") and fitted.smoother_ is None:
        raise click.ClickException(f"{model} has no Kalman smoother (kalman.json); retrain it or "
                                   "use --smooth none")
    width, height = (int(v) for v in size.split("x"))
    with ExitStack() as stack:
        src = stack.enter_context(open_source(source, width=width, height=height, fps=fps))
        total = src.length if max_frames is None or src.length is None else min(src.length,
                                                                                   max_frames)
        progress_bar = stack.enter_context(bar("track", total, disable=src.live))
        writer = None
        if snapshots is not None:
            writer = stack.enter_context(SnapshotWriter(snapshots, arm, every=every))

        def progress(done, rate):
            progress_bar.update(1)
            if src.live and done % 30 == 0:
                click.echo(f"\rtrack: {done} frames, {rate:.1f} FPS", err=True, nl=False)

        run = track_source(
            src, tracker, output, smoother=fitted.smoother_, smooth=smooth, max_frames=max_frames,
            on_row=(lambda row: click.echo(json.dumps(row))) if json_lines else None,
            on_frame=writer,
            on_bad_frame=lambda bad: click.echo(f"o3dtrack: frame {bad.index}: {bad.reason}",
                                                err=True),
            progress=progress)
    if run.ended:
        click.echo(f"o3dtrack: {run.ended}; the {len(run.frames)} rows before it are in {output}",
                   err=True)
    summary = ", ".join(f"{k} {v}" for k, v in run.counts.items())
    click.echo(f"{output}: {len(run.frames)} frames ({summary}), {run.fps:.1f} FPS, smoothing "
               f"{run.mode}", err=json_lines)
