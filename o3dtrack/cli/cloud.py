"""``o3dtrack cloud``."""

from pathlib import Path

import click

from o3dtrack.cli.options import arm_option, calib_option, check_pairs, output_option

#: The file types the cloud is written as (Open3D picks the format from the suffix).
CLOUD_SUFFIXES = (".ply", ".pcd")


@click.command("cloud")
@click.argument("recordings", metavar="RECORDING...", nargs=-1, required=True,
                type=click.Path(path_type=Path))
@calib_option(multiple=True)
@click.option("--frame", "index", type=click.IntRange(min=0), default=0, show_default=True,
              help="The frame of each recording to bring over, by its index (from 0).")
@output_option(required=False, help="Write the cloud(s), in the robot frame, to this .ply / .pcd "
                                    "file.")
@click.option("--all-points", is_flag=True,
              help="Keep every pixel, not only the arm (no background subtraction).")
@arm_option
def command(recordings, calib, index, output, all_points, arm):
    """Bring a frame's cloud from each RECORDING (one per camera, each with its --calib) into
    the robot frame (the unified frame).

    With two or more cameras it prints how far each cloud lies from the others.
    """
    from dataclasses import replace

    import numpy as np

    from o3dtrack.errors import OutputError
    from o3dtrack.io.recording import Recording
    from o3dtrack.vision.camera import Camera
    from o3dtrack.vision.cloud import mean_distance, write_cloud

    check_pairs(recordings, calib)
    if output is not None and output.suffix.lower() not in CLOUD_SUFFIXES:
        raise OutputError(f"{output}: a cloud is written as {' or '.join(CLOUD_SUFFIXES)}")
    clouds = []
    for path, calib_path in zip(recordings, calib):
        rec, camera = Recording(path), Camera.load(calib_path, arm, require_mask=False)
        if index >= len(rec):
            raise click.BadParameter(f"{path} has {len(rec)} frames", param_hint="--frame")
        if all_points:
            camera = replace(camera, mask=None)
        clouds.append(camera.cloud(rec.frame(index)))
        note = " (no background model: all points)" if camera.mask is None and not all_points \
            else ""
        click.echo(f"{path} frame {index}: {len(clouds[-1])} points{note}")
    for i, points in enumerate(clouds if len(clouds) > 1 else []):
        others = np.concatenate([c for j, c in enumerate(clouds) if j != i])
        click.echo(f"  {recordings[i]}: mean distance to the other cameras' points "
                   f"{mean_distance(points, others) * 1000:.1f} mm")
    if output is not None:
        click.echo(f"wrote {write_cloud(output, np.concatenate(clouds))}")
