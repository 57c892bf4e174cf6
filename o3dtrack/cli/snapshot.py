"""``o3dtrack snapshot``."""

from pathlib import Path

import click

from o3dtrack.cli.options import arm_option, calib_option, output_option, size_option


@click.command("snapshot")
@click.argument("recording", type=click.Path(path_type=Path))
@calib_option()
@click.option("--model", type=click.Path(file_okay=False, path_type=Path),
              help="Draw this model's estimate of the frame (graph or CNN).")
@click.option("--logged", is_flag=True, help="Draw the robot log's state at the frame instead.")
@click.option("--frame", "index", type=click.IntRange(min=0), default=0, show_default=True,
              help="The frame to render, by its index (from 0).")
@output_option(help="PNG to write.")
@size_option("800x600", "Image size, WxH.")
@arm_option
def command(recording, calib, model, logged, index, output, size, arm):
    """Render one frame of RECORDING headless: its arm cloud in the robot frame and the skeleton
    over it; with a graph model that learned the arm's shape, that shape too (orange), posed at
    the estimate."""
    import numpy as np

    from o3dtrack.io.recording import Recording
    from o3dtrack.report.snapshots import SnapshotRenderer
    from o3dtrack.tracking.models import load_model
    from o3dtrack.tracking.trackers import make_tracker
    from o3dtrack.vision.camera import Camera

    camera = Camera.load(calib, arm)
    rec = Recording(recording)
    if index >= len(rec):
        raise click.BadParameter(f"{recording} has {len(rec)} frames", param_hint="--frame")
    points = camera.cloud(rec.frame(index))
    angles, shape = None, None
    if logged:
        truth, inside = rec.state_at()
        if not inside[index]:
            raise click.ClickException(f"{recording}: no robot state at frame {index}")
        angles = np.radians(truth[index])
    elif model is not None:
        fitted = load_model(model, arm)
        shape = getattr(fitted, "shape_", None)
        result = make_tracker(fitted, camera).estimate(points)
        if result.status != "ok":
            click.echo(f"o3dtrack: frame {index}: {result.status}; drawing the cloud only", err=True)
        angles = result.angles
    with SnapshotRenderer(*size) as renderer:
        renderer.render(points, None if angles is None else arm.key_points(angles), output,
                        surface=None if shape is None or angles is None
                        else shape.posed_surface(angles)[0])
    drawn = "" if angles is None else \
        ", angles " + ", ".join(f"{a:.1f}" for a in np.degrees(angles)) + " deg"
    click.echo(f"wrote {output} ({len(points)} points{drawn})")
