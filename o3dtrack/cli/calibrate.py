"""``o3dtrack calibrate``."""

from pathlib import Path

import click

from o3dtrack.cli.options import (
    arm_option,
    bar,
    info,
    output_option,
    pose_option,
    prepare_output,
    topic_options,
    updater,
)


@click.command("calibrate")
@click.argument("recordings", metavar="RECORDING...", nargs=-1, required=True,
                type=click.Path(path_type=Path))
@pose_option("B,L,R in degrees held throughout each RECORDING, in order [default: read from its "
             "robot_state.csv, every still stretch a pose].")
@click.option("--background", type=click.Path(path_type=Path),
              help="A training recording to fit the background subtractor on, or a fitted one "
                   "(.npz). Without it the arm is segmented by geometry (above the table).")
@output_option(required=False,
               help="Calibration file [default: calib/<camera>.json, camera = recording folder "
                    "name].")
@click.option("--frames", type=click.IntRange(min=1), default=30, show_default=True,
              help="Frames averaged per pose.")
@click.option("--max-residual", type=click.FloatRange(min=0, min_open=True),
              help="Largest acceptable fit residual, mm [default: the links' fitted thickness].")
@click.option("--refine", "refine_path", type=click.Path(path_type=Path),
              help="A training recording of this camera (with robot_state.csv): refine the pose "
                   "over its frames, so that every frame's points of each link agree; 12 of its "
                   "frames also join the holds as poses of the first fit. Needs --background.")
@click.option("--check", "checks", multiple=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Instead of calibrating, compare two calibrated cameras (give --check twice, "
                   "and as RECORDING... each camera's recording of the same run): how far apart "
                   "their arm clouds are where both see the arm.")
@click.option("--robot-log", "robot_logs", multiple=True,
              type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="The robot log (robot_state.csv) of each RECORDING that is a bag, in order: "
                   "a bag holds none, and the still stretches of the log are the poses.")
@topic_options
@arm_option
def command(recordings, poses, background, output, frames, max_residual, refine_path, checks,
            robot_logs, depth_topic, color_topic, arm):
    """Solve a camera's cam2robot from each RECORDING of the arm held still in known poses.

    Hold the arm still in several poses (the arm file's reference poses, 45,60,30 90,60,30
    135,60,30, are the default of `simulate --trajectory hold`) and log its state; each still
    stretch of robot_state.csv becomes one pose of a joint fit. Poses at several headings (B)
    pin the rotation down; a single pose leaves it loose by a degree or more.

    Writes the calibration JSON (its fields: docs/formats.md); with --background, also the
    fitted background subtractor beside it (<camera>.background.npz), where `track` and
    `cloud` find it.

    A RECORDING (and --background, --refine) may also be a bag, as `track` takes it; a bag
    holds no robot log, so give its log with --robot-log, or its pose with --pose.
    """
    import tempfile

    if poses and len(poses) != len(recordings):
        raise click.BadParameter(f"give one --pose per recording ({len(recordings)}), or none",
                                 param_hint="--pose")
    if refine_path is not None and background is None:
        raise click.BadParameter("refining needs the arm's mask: give --background too",
                                 param_hint="--refine")
    if robot_logs and len(robot_logs) != len(recordings):
        raise click.BadParameter(f"give one --robot-log per recording ({len(recordings)}), or "
                                 "none", param_hint="--robot-log")
    logs = list(robot_logs) or [None] * len(recordings)
    with tempfile.TemporaryDirectory(prefix="o3dtrack-calibrate-") as scratch:
        def folder(path, log=None):
            return _as_folder(path, scratch, depth_topic, color_topic, log)

        if checks:
            _check(checks, [folder(r, log) for r, log in zip(recordings, logs)], frames, arm)
            return
        name = _camera_name(recordings[0])
        recordings = [folder(r, log) for r, log in zip(recordings, logs)]
        if background is not None and Path(background).suffix != ".npz":
            background = folder(background)
        refine_path = None if refine_path is None else folder(refine_path)
        _calibrate(recordings, poses, background, output, frames, max_residual, refine_path,
                   arm, name)


def _camera_name(path):
    """The camera a recording is of, by its name: a frame folder's, or a bag's without its
    suffix."""
    path = Path(path).resolve()
    return path.stem if path.is_file() else path.name


def _as_folder(path, scratch, depth_topic, color_topic, robot_log=None):
    """A frame folder of ``path``: itself, or a bag converted under ``scratch`` (with
    ``robot_log``)."""
    from o3dtrack.io.convert import as_recording

    with bar(f"calibrate: read {Path(path).name}") as b:
        return as_recording(path, scratch, depth_topic=depth_topic, color_topic=color_topic,
                            robot_log=robot_log, progress=lambda frame: b.update()).path


def _calibrate(recordings, poses, background, output, frames, max_residual, refine_path, arm,
               name):
    from o3dtrack.io.recording import Recording
    from o3dtrack.vision.calibration import calibrate_camera

    recs = [Recording(r) for r in recordings]
    output = output or prepare_output(Path("calib") / f"{name}.json")
    calib = calibrate_camera(recs, arm, output, background=background,
                             poses_deg=list(poses) or None, frames=frames,
                             max_residual=None if max_residual is None else max_residual / 1000,
                             training=refine_path, log=info, camera=name)
    d = calib.details
    click.echo(f"{output}: residual {calib.residual_mm:.2f} mm, links {d['coverage_mm']:.2f} mm from "
               f"the points, {d['arm_points']} arm points ({d['method']}), poses "
               f"{calib.reference_pose_deg}")
    _report(calib, recs[0], arm, "held poses")
    if refine_path is not None:
        from o3dtrack.vision.refine import refine_calibration

        train = Recording(refine_path)
        with bar("calibrate: read training frames") as b:
            def progress(done, total):
                b.total = total
                updater(b)(done)
            calib, result = refine_calibration(output, train, arm, progress=progress, log=info)
        r = calib.details["refined"]
        click.echo(f"{output}: refined over {r['frames']} frames of {refine_path} in "
                   f"{r['rounds_run']} rounds: the frames agree on each link's surface within "
                   f"{r['spread_mm']:.2f} mm (depth noise {r['depth_noise_mm']:.1f} mm)")
        _report(calib, recs[0], arm, "refined")


def _check(calibs, recordings, frames, arm):
    """``--check A.json --check B.json RA RB``: the two cameras' clouds against each other."""
    from o3dtrack.io.recording import Recording
    from o3dtrack.vision.camera import Camera
    from o3dtrack.vision.cross_check import cross_check

    if len(calibs) != 2 or len(recordings) != 2:
        raise click.BadParameter(f"give --check twice and two recordings, one per camera ("
                                 f"{len(calibs)} calibrations, {len(recordings)} recordings)",
                                 param_hint="--check")
    cameras = [Camera.load(c, arm) for c in calibs]
    result = cross_check([Recording(r) for r in recordings], cameras, frames=frames)
    click.echo(result.describe(cameras[0].name, cameras[1].name))


def _report(calib, recording, arm, label):
    """The calibration's error against the simulator's camera_pose.json, where there is one."""
    from o3dtrack.vision.calibration import pose_error, workspace_error

    if recording.cam2robot is not None:
        rot, origin, _ = pose_error(calib.cam2robot, recording.cam2robot)
        mean = workspace_error(calib.cam2robot, recording.cam2robot, arm)
        click.echo(f"  {label}, against camera_pose.json: rotation {rot:.2f} deg, robot origin "
                   f"{origin * 1000:.1f} mm, working space {mean * 1000:.1f} mm mean")
