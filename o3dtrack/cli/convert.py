"""``o3dtrack convert``."""

from pathlib import Path

import click

from o3dtrack.cli.options import (
    bar,
    camera_rate,
    info,
    no_colour_note,
    output_option,
    topic_options,
)


@click.command("convert")
@click.argument("source", metavar="SOURCE")
@output_option(folder=None, help="A frame folder to write (new or empty), or a ROS bag: "
                                 "OUT.bag (ROS1), OUT.db3 (ROS2) or OUT.mcap, in "
                                 "realsense-ros's topics.")
@click.option("--robot-log", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="A robot_state.csv to attach to the frame folder (a source with no robot "
                   "log of its own, such as a camera's bag).")
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True),
              help="Stop this many seconds after the first frame (needed for a live camera).")
@topic_options
@click.option("--color-format", type=click.Choice(["png", "jpg"]), default="png",
              show_default=True, help="The frame folder's colour images (PNG keeps them as "
                                      "they came).")
@click.option("--size", type=click.Choice(["640x480", "848x480"]), default="640x480",
              show_default=True, help="Depth mode of a live camera.")
@click.option("--fps", type=click.FloatRange(min=6, max=90), default=30.0, show_default=True,
              help="Frame rate of a live camera (a whole number its depth mode offers).")
def command(source, output, robot_log, seconds, depth_topic, color_topic, color_format, size, fps):
    """Convert SOURCE into a frame folder, or a frame folder into a ROS bag.

    SOURCE is anything `track` reads: a frame folder, a librealsense .bag or .db3, a ROS bag
    (realsense-ros's .bag, .db3, .mcap or ROS2 bag folder), or realsense[:SERIAL] with
    --seconds. A conversion stopped part way leaves a frame folder that reads, with the frames
    it got to.
    """
    from o3dtrack.errors import SourceError
    from o3dtrack.io.convert import convert, output_kind
    from o3dtrack.io.sources import open_source

    kind = output_kind(output)
    if kind == "folder":
        if output.exists() and (not output.is_dir() or any(output.iterdir())):
            raise SourceError(f"{output}: exists and is not an empty folder")
    elif output.exists():
        raise SourceError(f"{output}: exists already")
    live = source == "realsense" or source.startswith("realsense:")
    if live and seconds is None:
        raise click.BadParameter("a live camera needs --seconds", param_hint="--seconds")
    if live:
        fps = camera_rate(fps)
    if robot_log is not None and kind != "folder":
        raise click.BadParameter("a robot log goes into a frame folder, not a bag",
                                 param_hint="--robot-log")
    width, height = (int(v) for v in size.split("x"))
    opened = open_source(source, width=width, height=height, fps=fps, depth_topic=depth_topic,
                         color_topic=color_topic, color=True)
    if robot_log is not None and opened.recording is not None and \
            (opened.recording.path / "robot_state.csv").is_file():
        info(f"{output}: the robot log is {robot_log}, not {source}'s own robot_state.csv")
    no_colour_note(opened)
    with opened, bar(f"convert {Path(source).name or source}", opened.length) as b:
        done = convert(opened, output, robot_log=robot_log, seconds=seconds,
                       color_format="." + color_format, progress=lambda frame: b.update())
    line = f"{output}: {done['frames']} frames"
    if done["skipped"]:
        line += f", {done['skipped']} frames left out (unreadable, or out of time order)"
    if done["robot_log"]:
        line += ", robot log attached"
    click.echo(line)
    if done["robot_log"] and done["frames_outside_log"] == done["frames"]:
        click.echo("o3dtrack: warning: no frame falls within the robot log's times: the log "
                   "and the frames must be on one clock (a bag's frames carry their header "
                   "stamps)", err=True)
    elif done["frames_outside_log"]:
        info(f"{output}: {done['frames_outside_log']} frames fall outside the robot log's span")
    if done["ended"]:
        click.echo(f"o3dtrack: warning: {done['ended']}", err=True)
