"""``o3dtrack export-calib``."""

from pathlib import Path

import click

from o3dtrack.cli.options import output_option
from o3dtrack.io.calibfile import DEFAULT_CHILD, DEFAULT_PARENT, EXPORT_FORMATS


@click.command("export-calib")
@click.argument("calib", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--format", "fmt", type=click.Choice(EXPORT_FORMATS), default="tf-yaml",
              show_default=True,
              help="ros-static: the arguments of tf2_ros's static_transform_publisher, "
                   "positional (x y z qx qy qz qw parent child: ROS 1; ROS 2 takes them too, "
                   "with a deprecation warning); ros2-static: the same with ROS 2's flags (--x "
                   "... --frame-id --child-frame-id); tf-yaml: a geometry_msgs/TransformStamped "
                   "as YAML; json: frames, translation, quaternion and the 4x4 matrix.")
@click.option("--parent", default=DEFAULT_PARENT, show_default=True,
              help="The robot's base frame: the transform's parent (frame_id).")
@click.option("--child", default=DEFAULT_CHILD, show_default=True,
              help="The camera's frame: the transform's child (child_frame_id). The calibration "
                   "is of the frame the depth was read in (x right, y down, z ahead); for a "
                   "recording whose depth was aligned to colour, camera_color_optical_frame.")
@output_option(required=False, help="Write to this file [default: standard output].")
def command(calib, fmt, parent, child, output):
    """Write the calibration CALIB's camera pose for ROS: the transform from the robot's base to the
    camera (cam2robot, the camera's pose in the robot frame), translation in metres, rotation
    as a quaternion (x, y, z, w).

    \b
    ros2 run tf2_ros static_transform_publisher \\
        $(o3dtrack export-calib calib/left.json --format ros2-static)
    """
    from o3dtrack.errors import OutputError
    from o3dtrack.io.calibfile import export_calibration, read_calibration

    text = export_calibration(read_calibration(calib), fmt, parent=parent, child=child)
    if output is None:
        click.echo(text, nl=False)
        return
    try:
        output.write_text(text)
    except OSError as exc:
        raise OutputError(f"{output}: cannot write ({exc.strerror or exc})") from None
    click.echo(f"wrote {output} ({fmt}, {parent} -> {child})", err=True)
