"""``o3dtrack snapshot``."""

from pathlib import Path

import click

from o3dtrack.cli.options import arm_option, calib_option, output_option, size_option


class View(click.ParamType):
    """``AZIMUTH,ELEVATION[,ZOOM]``: where the snapshot looks from."""

    name = "AZ,EL[,ZOOM]"

    def convert(self, value, param, ctx):
        from o3dtrack.report.snapshots import view_from

        if isinstance(value, dict):
            return value
        try:
            parts = [float(v) for v in str(value).split(",")]
        except ValueError:
            parts = []
        if len(parts) not in (2, 3) or not -90 <= parts[1] <= 90 or \
                (len(parts) == 3 and parts[2] <= 0):
            self.fail(f"expected AZIMUTH,ELEVATION[,ZOOM] in degrees (elevation -90..90, zoom > 0), "
                      f"got {value!r}", param, ctx)
        return view_from(*parts)


@click.command("snapshot")
@click.argument("recording", type=click.Path(path_type=Path))
@calib_option()
@click.option("--model", type=click.Path(file_okay=False, path_type=Path),
              help="Draw this model's estimate of the frame (graph or CNN), and colour the points "
                   "by their distance from the arm it estimates.")
@click.option("--logged", is_flag=True,
              help="Draw only the robot log's state at the frame (with --model, the log's "
                   "skeleton is drawn too, in blue, wherever the recording has one).")
@click.option("--frame", "index", type=click.IntRange(min=0), default=0, show_default=True,
              help="The frame to render, by its index (from 0).")
@output_option(help="PNG to write.")
@size_option("800x600", "Image size, WxH.")
@click.option("--view", type=View(), default=None,
              help="Look from AZIMUTH degrees about the robot's z axis (0: along +x) and "
                   "ELEVATION degrees above the table, with an optional Open3D ZOOM "
                   "[default: -31,29,0.4, a three-quarter view from the front left].")
@click.option("--with-image", is_flag=True,
              help="Place the camera's own colour image beside the 3D view.")
@click.option("--shape", "show_shape", is_flag=True,
              help="With a graph model that learned the arm's shape: draw that shape (violet), "
                   "posed at the estimate, instead of colouring the points by their distance.")
@arm_option
def command(recording, calib, model, logged, index, output, size, view, with_image, show_shape,
            arm):
    """Render one frame of RECORDING headless: its arm cloud in the robot frame, over the table's
    grid and the robot frame's axes, with the skeleton over it and a caption (frame, time,
    angles, error against the robot log, status). With --model the points are coloured by their
    distance from the estimated arm (green on it, red 2 cm off) and the log's skeleton is drawn
    in blue beside the estimate's red (hidden under it where the two agree)."""
    import numpy as np

    from o3dtrack.io.recording import Recording
    from o3dtrack.report.snapshots import SnapshotRenderer, caption_lines, surface_distances
    from o3dtrack.tracking.models import load_model
    from o3dtrack.tracking.trackers import make_tracker
    from o3dtrack.vision.camera import Camera

    camera = Camera.load(calib, arm)
    rec = Recording(recording)
    if index >= len(rec):
        raise click.BadParameter(f"{recording} has {len(rec)} frames", param_hint="--frame")
    frame = rec.frame(index)
    points = camera.cloud(frame)
    truth_deg = None
    if rec.robot_state is not None:
        truth, inside = rec.state_at()
        truth_deg = truth[index] if inside[index] else None
    angles, shape, status = None, None, None
    if logged:
        if truth_deg is None:
            raise click.ClickException(f"{recording}: no robot state at frame {index}")
        angles = np.radians(truth_deg)
    elif model is not None:
        fitted = load_model(model, arm)
        shape = getattr(fitted, "shape_", None)
        result = make_tracker(fitted, camera).estimate(points)
        status = result.status
        if result.status != "ok":
            click.echo(f"o3dtrack: frame {index}: {result.status}; drawing the cloud only", err=True)
        else:
            angles = result.angles
    estimate = model is not None and not logged and angles is not None
    error = np.degrees(angles) - truth_deg if estimate and truth_deg is not None else None
    with SnapshotRenderer(*size, view=view) as renderer:
        renderer.render(
            points, None if angles is None else arm.key_points(angles), output,
            surface=None if not show_shape or shape is None or angles is None
            else shape.posed_surface(angles)[0],
            logged=arm.key_points(np.radians(truth_deg)) if estimate and truth_deg is not None
            else None,
            distances=None if angles is None or (show_shape and shape is not None)
            else surface_distances(arm, points, angles),
            caption=caption_lines(index, float(rec.timestamps[index]), angles,
                                  status or ("logged" if logged else None), error),
            side=frame.color if with_image else None)
    drawn = "" if angles is None else \
        ", angles " + ", ".join(f"{a:.1f}" for a in np.degrees(angles)) + " deg"
    click.echo(f"wrote {output} ({len(points)} points{drawn})")
