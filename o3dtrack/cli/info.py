"""``o3dtrack info``."""

from pathlib import Path

import click

from o3dtrack.cli.options import topic_options


@click.command("info")
@click.argument("path", metavar="PATH", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True,
              help="Print one JSON object (its `kind` says what PATH is) instead of lines to read.")
@topic_options
def command(path, as_json, depth_topic, color_topic):
    """Say what PATH holds: any input an o3dtrack command takes, told apart by its content.

    \b
    a frame folder       frames, resolution, frame rate, duration, robot log
    a folder of cameras  each camera's frame folder, as above (simulate writes one)
    FILE.bag, FILE.db3,  a RealSense recording (librealsense or realsense-ros):
    FILE.mcap            streams, frames, resolution, frame rate, duration
    a calibration .json  its camera, residual, the camera's pose in the robot frame
                         (mm, quaternion, roll-pitch-yaw), its background subtractor
    a model directory    its kind, training data and errors
    """
    from o3dtrack.io.describe import describe, json_text, text_lines

    description = describe(path, depth_topic=depth_topic, color_topic=color_topic)
    if as_json:
        click.echo(json_text(description))
    else:
        for line in text_lines(description):
            click.echo(line)
