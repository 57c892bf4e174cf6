"""The ``o3dtrack`` command: parse options, call the library, write. Nothing else lives here."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from o3dtrack import __version__
from o3dtrack.errors import O3dTrackError


def main():
    """Entry point: every O3dTrackError becomes one line on stderr and exit status 1.

    Ctrl-C stops with status 130; what a command had written stays on disk (writers flush per frame).
    """
    try:
        cli(standalone_mode=False)
    except O3dTrackError as exc:
        click.echo(f"o3dtrack: error: {exc}", err=True)
        sys.exit(1)
    except click.exceptions.Abort:
        click.echo("o3dtrack: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except ImportError as exc:
        click.echo(f"o3dtrack: error: {_missing_dependency(exc)}", err=True)
        sys.exit(1)


_SYSTEM_LIBRARIES = {"libusb-1.0": "libusb-1.0-0", "libEGL": "libegl1 libegl-mesa0",
                     "libGL": "libgl1 libgl1-mesa-dri"}


def _missing_dependency(exc):
    """One line that says what to install for an ImportError."""
    if exc.name == "open3d":
        return ("Open3D is not installed: pip install 'o3dtrack[cpu]' (open3d-cpu, Linux x86-64) "
                "or 'o3dtrack[open3d]'")
    for library, package in _SYSTEM_LIBRARIES.items():
        if library in str(exc):
            return f"{exc} (on Debian/Ubuntu: sudo apt-get install {package})"
    return f"{exc} (a dependency is missing; see the README's set-up command)"


def _floats(text, count, name):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise click.BadParameter(f"expected {count} comma-separated numbers, got {text!r}",
                                 param_hint=name) from None
    if len(values) != count:
        raise click.BadParameter(f"expected {count} comma-separated numbers, got {len(values)}",
                                 param_hint=name)
    return values


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="o3dtrack")
def cli():
    """Track a 3-DOF robot arm's joint angles from RGB-D cameras (Open3D)."""


@cli.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--trajectory", "kind", type=click.Choice(["grid", "squares", "hold"]),
              default="squares", show_default=True,
              help="grid: sweep the working area (training run); squares: the tool draws squares "
                   "(test run); hold: stay still at each --pose in turn (calibration).")
@click.option("--pose", "poses", multiple=True,
              help="B,L,R in degrees for --trajectory hold; repeat for several poses "
                   "[default: the arm's calibration poses 45,60,30 90,60,30 135,60,30].")
@click.option("--frames", type=click.IntRange(min=1),
              help="Number of frames [default: the whole trajectory: grid 4240, squares 980, "
                   "hold 30 per pose]. Fewer frames give the start of the same motion.")
@click.option("--speed", type=click.FloatRange(min=0, min_open=True), default=1.0,
              show_default=True, help="Play the motion this many times faster.")
@click.option("--fps", type=click.FloatRange(min=1, max=90), default=6.0, show_default=True,
              help="Camera frame rate.")
@click.option("--noise", type=click.Choice(["d435", "none"]), default="d435", show_default=True,
              help="Depth noise model; 'none' keeps only the 1 mm quantisation.")
@click.option("--cameras", default="left,right", show_default=True,
              help="Which of the two rig cameras to render.")
@click.option("--clutter", type=click.IntRange(min=0), default=6, show_default=True,
              help="Number of random objects in the background.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seeds the noise and clock jitter: same seeds, same files.")
@click.option("--scene-seed", type=int, default=0, show_default=True,
              help="Seeds the clutter layout; keep it the same for runs of one rig.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Arm description TOML [default: the bundled uArm Swift Pro].")
@click.option("--overwrite", is_flag=True,
              help="Replace recordings already in OUT (folders with an intrinsic.json only).")
def simulate(out, kind, poses, frames, speed, fps, noise, cameras, clutter, seed, scene_seed,
             arm_path, overwrite):
    """Simulate the arm seen by two D435-like cameras; write OUT/left and OUT/right.

    Each is an Open3D frame folder (SPEC.md) with robot_state.csv logged at 5 Hz, the true
    camera_pose.json and ground-truth masks/.
    """
    from tqdm import tqdm

    from o3dtrack.robot import ArmModel
    from o3dtrack.sim.camera import NoiseModel
    from o3dtrack.sim.simulate import azimuth_deg, default_rig, make_trajectory
    from o3dtrack.sim.simulate import simulate as run

    arm = ArmModel.load(arm_path)
    rig = {c.name: c for c in default_rig()}
    names = [n.strip() for n in cameras.split(",") if n.strip()]
    unknown = [n for n in names if n not in rig]
    if unknown or not names:
        raise click.BadParameter(f"choose from {', '.join(rig)}", param_hint="--cameras")
    pose_deg = [_floats(p, 3, "--pose") for p in poses] or None
    if overwrite:
        import shutil

        for name in names:
            folder = out / name
            if folder.exists():
                if not (folder / "intrinsic.json").is_file():
                    raise click.BadParameter(f"{folder} is not a recording; not replacing it",
                                             param_hint="--overwrite")
                shutil.rmtree(folder)
    natural = make_trajectory(kind, arm, pose_deg=pose_deg, fps=fps,
                              toward_deg=azimuth_deg(rig["left"]))
    motion = make_trajectory(kind, arm, pose_deg=pose_deg, fps=fps,
                             toward_deg=azimuth_deg(rig["left"]), duration=natural.duration / speed)
    total = frames or int(round(motion.duration * fps)) + 1
    with tqdm(total=total, desc=f"simulate {kind}", unit="frame", file=sys.stderr) as bar:
        report = run(out, motion, frames=total, fps=fps, cameras=[rig[n] for n in names],
                     noise=NoiseModel.from_name(noise), seed=seed, scene_seed=scene_seed,
                     clutter=clutter,
                     progress=lambda done: bar.update(done - bar.n))
    render_ms = ", ".join(f"{name} {1000 * s / report.frames:.1f} ms"
                          for name, s in report.render_seconds.items())
    click.echo(f"wrote {report.frames} frames x {len(report.cameras)} cameras to {out} in "
               f"{report.seconds:.1f} s ({report.frames_per_second:.1f} frames/s per camera, "
               f"render {render_ms} per frame)")


@cli.command()
@click.argument("recording", type=click.Path(path_type=Path))
def info(recording):
    """Summarise a recording folder: frames, camera, timestamps, robot log."""
    from o3dtrack.io.recording import Recording

    rec = Recording(recording)
    K = rec.intrinsic_matrix
    click.echo(f"{rec.path}: {len(rec)} frames, {rec.width}x{rec.height}, "
               f"fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f}, "
               f"depth_scale={rec.depth_scale:g}")
    if len(rec):
        t = rec.timestamps
        click.echo(f"  frames {t[0]:.3f}..{t[-1]:.3f} s ({len(t) / max(t[-1] - t[0], 1e-9):.2f} FPS)"
                   if len(t) > 1 else f"  one frame at {t[0]:.3f} s")
    if rec.robot_state is not None:
        log_t = rec.robot_state[0]
        _, inside = rec.state_at()
        click.echo(f"  robot log: {len(log_t)} rows, {log_t[0]:.3f}..{log_t[-1]:.3f} s; "
                   f"{int((~inside).sum())} frames outside its span")
    click.echo(f"  camera pose: {'yes' if rec.cam2robot is not None else 'no'}; "
               f"masks: {'yes' if rec.mask_files is not None else 'no'}")


def _background_for(calib):
    """The background subtractor stored beside a calibration file, or None."""
    from o3dtrack.background import KMeansBackground

    path = calib.background_path()
    return KMeansBackground.load(path) if path is not None and path.exists() else None


@cli.command()
@click.argument("recordings", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--pose", "poses", multiple=True,
              help="B,L,R in degrees held throughout each RECORDING, in order [default: read "
                   "from its robot_state.csv, every still stretch a pose].")
@click.option("--background", type=click.Path(path_type=Path),
              help="A training recording to fit the background subtractor on, or a fitted one "
                   "(.npz). Without it the arm is segmented by geometry (above the table).")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Calibration file [default: calib/<camera>.json, camera = recording folder name].")
@click.option("--frames", type=click.IntRange(min=1), default=30, show_default=True,
              help="Frames averaged per pose.")
@click.option("--max-residual", type=click.FloatRange(min=0, min_open=True), default=8.0,
              show_default=True, help="Largest acceptable fit residual, mm.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Arm description TOML [default: the bundled uArm Swift Pro].")
def calibrate(recordings, poses, background, output, frames, max_residual, arm_path):
    """Solve a camera's cam2robot from recordings of the arm held still in known poses.

    Hold the arm still in several poses (the arm file's reference poses, 45,60,30 90,60,30
    135,60,30, are the default of `simulate --trajectory hold`) and log its state; each still
    stretch of robot_state.csv becomes one pose of a joint fit. Three headings give about 0.4 deg
    and 1 mm on the simulator, one pose about 1-2 deg.

    Writes the SPEC calibration JSON; with --background, also the fitted background subtractor
    beside it (<camera>.background.npz), where `track` and `cloud` find it.
    """
    import numpy as np

    from o3dtrack.background import KMeansBackground
    from o3dtrack.calibrate import CalibrationError, calibrate as solve, pose_error, still_segments
    from o3dtrack.calibrate import still_view
    from o3dtrack.io.recording import Recording
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    recs = [Recording(r) for r in recordings]
    if poses and len(poses) != len(recs):
        raise click.BadParameter(f"give one --pose per recording ({len(recs)}), or none",
                                 param_hint="--pose")
    camera = recs[0].path.resolve().name
    output = output or Path("calib") / f"{camera}.json"
    model = None
    if background is not None:
        if background.suffix == ".npz":
            model = KMeansBackground.load(background)
        else:
            click.echo(f"fitting the background subtractor on {background} ...", err=True)
            model = KMeansBackground().fit(Recording(background))
    views = []
    for k, rec in enumerate(recs):
        if poses:
            held = [(None, np.asarray(_floats(poses[k], 3, "--pose")))]
        elif rec.robot_state is not None:
            held = still_segments(rec)
            if not held:
                raise CalibrationError(f"{rec.path}: robot_state.csv never shows the arm still")
        else:
            raise CalibrationError(f"{rec.path}: no robot_state.csv; give the pose held with --pose")
        for indices, pose in held:
            views.append(still_view(rec, arm.check_angles(np.radians(pose)), frames=frames,
                                    background=model, indices=indices))
    calib = solve(views, arm, camera=camera, max_residual=max_residual / 1000)
    calib.intrinsic = dict(recs[0].metadata)
    if model is not None:
        calib.background = f"{output.stem}.background.npz"
        output.parent.mkdir(parents=True, exist_ok=True)
        model.save(output.parent / calib.background)
    calib.save(output)
    d = calib.details
    click.echo(f"{output}: residual {calib.residual_mm:.2f} mm, links {d['coverage_mm']:.2f} mm from "
               f"the points, {d['arm_points']} arm points ({d['method']}), poses "
               f"{calib.reference_pose_deg}")
    if recs[0].cam2robot is not None:
        rot, origin, workspace = pose_error(calib.cam2robot, recs[0].cam2robot)
        click.echo(f"  against camera_pose.json: rotation {rot:.2f} deg, robot origin "
                   f"{origin * 1000:.1f} mm, working space up to {workspace * 1000:.1f} mm")


@cli.command()
@click.argument("recordings", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--calib", "calibs", multiple=True, required=True,
              type=click.Path(dir_okay=False, path_type=Path),
              help="Calibration file of each RECORDING, in order.")
@click.option("--frame", "index", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the cloud(s), in the robot frame, to this .ply / .pcd file.")
@click.option("--all-points", is_flag=True,
              help="Keep every pixel, not only the arm (no background subtraction).")
def cloud(recordings, calibs, index, output, all_points):
    """Bring a frame's cloud from each camera into the robot frame (the unified frame).

    With two or more cameras it prints how far each cloud lies from the others.
    """
    import numpy as np
    import open3d as o3d

    from o3dtrack.calibrate import Calibration
    from o3dtrack.cloud import arm_cloud, mean_distance, to_open3d
    from o3dtrack.io.recording import Recording

    if len(calibs) != len(recordings):
        raise click.BadParameter(f"give one --calib per recording ({len(recordings)})",
                                 param_hint="--calib")
    clouds = []
    for rec_path, calib_path in zip(recordings, calibs):
        rec, calib = Recording(rec_path), Calibration.load(calib_path)
        if index >= len(rec):
            raise click.BadParameter(f"{rec_path} has {len(rec)} frames", param_hint="--frame")
        frame = rec.frame(index)
        model = None if all_points else _background_for(calib)
        mask = model.predict(frame) if model is not None else frame.depth > 0
        clouds.append(arm_cloud(frame, mask, calib.cam2robot, flying=model is not None))
        click.echo(f"{rec_path} frame {index}: {len(clouds[-1])} points"
                   + ("" if model is not None or all_points else " (no background model: all points)"))
    if len(clouds) > 1:
        for i, a in enumerate(clouds):
            others = np.concatenate([c for j, c in enumerate(clouds) if j != i])
            click.echo(f"  {recordings[i]}: mean distance to the other cameras' points "
                       f"{mean_distance(a, others) * 1000:.1f} mm")
    if output is not None:
        if not o3d.t.io.write_point_cloud(str(output), to_open3d(np.concatenate(clouds))):
            raise click.ClickException(f"cannot write {output}")
        click.echo(f"wrote {output}")


@cli.group()
def bench():
    """Benchmarks that print tables (accuracy and ms per frame, one thread)."""


@bench.command("background")
@click.argument("train", type=click.Path(path_type=Path))
@click.argument("test", type=click.Path(path_type=Path))
@click.option("--every", type=click.IntRange(min=1), default=3, show_default=True,
              help="Score every N-th test frame.")
def bench_background(train, test, every):
    """Background subtractors on a recording with ground-truth masks: arm-mask IoU, ms per frame.

    TRAIN fits each subtractor; TEST (a simulated recording, with masks/) scores it. Also times the
    point cloud made from the k-means mask.
    """
    from o3dtrack.background import KMeansBackground, MOG2Background
    from o3dtrack.bench import background_table
    from o3dtrack.io.recording import Recording

    test_rec = Recording(test)
    if test_rec.mask_files is None:
        raise click.BadParameter(f"{test} has no masks/ to score against", param_hint="TEST")
    models = {"k-means, grey + depth": KMeansBackground(),
              "k-means, grey only (the paper)": KMeansBackground(use_depth=False),
              "OpenCV MOG2, grey": MOG2Background()}
    click.echo(background_table(models, Recording(train), test_rec, every=every))


def _calibration_and_background(calib_path):
    from o3dtrack.calibrate import Calibration, CalibrationError

    calib = Calibration.load(calib_path)
    model = _background_for(calib)
    if model is None:
        raise CalibrationError(f"{calib_path}: no background subtractor beside it; calibrate with "
                               "--background TRAINING_RECORDING first")
    return calib, model


@cli.group()
def train():
    """Train a model on a training recording (with its robot log)."""


@train.command("graph")
@click.option("--train", "train_path", required=True, type=click.Path(path_type=Path),
              help="Training recording (the grid run), with robot_state.csv.")
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The camera's calibration (with its background subtractor beside it).")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Model directory to write.")
@click.option("--n-kmeans", type=click.IntRange(min=4), default=40, show_default=True)
@click.option("--n-graph", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def train_graph_command(train_path, calib_path, output, n_kmeans, n_graph, arm_path):
    """Fit the skeleton graph over the training run and learn its Huber/Nyström correction."""
    from tqdm import tqdm

    from o3dtrack.io.recording import Recording
    from o3dtrack.pipeline import save_graph_model, train_graph
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    calib, background = _calibration_and_background(calib_path)
    rec = Recording(train_path)
    with tqdm(total=len(rec), desc="graph fit", unit="frame", file=sys.stderr) as bar:
        tracker, metrics = train_graph(rec, arm, calib.cam2robot, background,
                                       config={"n_kmeans": n_kmeans, "n_graph": n_graph},
                                       progress=lambda done: bar.update(done - bar.n))
    save_graph_model(output, tracker, training={"recording": str(train_path),
                                                "calibration": str(calib_path), **metrics})
    click.echo(f"{output}: trained on {metrics['frames']} frames; training MAE per angle "
               f"{metrics['train_mae_deg_raw']} deg raw, {metrics['train_mae_deg_corrected']} deg "
               "corrected")


@cli.command()
@click.argument("source", type=click.Path(path_type=Path))
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--model", "model_path", required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output CSV (SPEC), one row per frame, flushed as it goes.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def track(source, calib_path, model_path, output, arm_path):
    """Track the arm through a recording folder and write the SPEC CSV (minimal: graph models)."""
    from tqdm import tqdm

    from o3dtrack.io.output import TrackWriter
    from o3dtrack.io.recording import Recording
    from o3dtrack.pipeline import GraphTracker, TrackResult, load_graph_model
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    calib, background = _calibration_and_background(calib_path)
    config, correction = load_graph_model(model_path)
    tracker = GraphTracker(arm, calib.cam2robot, background, config, correction)
    rec = Recording(source)
    counts = {}
    with TrackWriter(output) as writer, tqdm(total=len(rec), desc="track", unit="frame",
                                             file=sys.stderr) as bar:
        for i in range(len(rec)):
            try:
                frame = rec.frame(i)
            except O3dTrackError as exc:  # a bad frame is a status, not the end of the stream
                click.echo(f"o3dtrack: frame {i}: {exc}", err=True)
                result, stamp = TrackResult("bad_frame"), float(rec.timestamps[i])
            else:
                result, stamp = tracker.track(frame), frame.timestamp
            writer.write(i, stamp, result)
            counts[result.status] = counts.get(result.status, 0) + 1
            bar.update(1)
    click.echo(f"{output}: {len(rec)} frames, " + ", ".join(f"{k} {v}" for k, v in counts.items()))


@cli.command()
@click.argument("track_csv", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--truth", required=True, type=click.Path(path_type=Path),
              help="The recording tracked, with robot_state.csv.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def evaluate(track_csv, truth, arm_path):
    """Compare a tracker CSV with the robot log: the paper's Table 3 metrics."""
    import numpy as np

    from o3dtrack.io.output import read_track
    from o3dtrack.io.recording import Recording
    from o3dtrack.metrics import tracking_errors
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    _, stamps, angles, tool, ok = read_track(track_csv)
    truth_deg, inside = Recording(truth).state_at(stamps)
    truth_tool = np.full_like(truth_deg, np.nan)
    truth_tool[inside] = arm.tool_from_angles(np.radians(truth_deg[inside])) * 1000
    m = tracking_errors(angles, truth_deg, tool, truth_tool, ok & inside)
    click.echo(f"{'frames':<16}{m['frames']:>10}   misses (status not ok) {m['misses']}")
    for j in range(3):
        click.echo(f"{f'MAE alpha{j}':<16}{m[f'mae_alpha{j}_deg']:>10.2f} deg")
    for axis in "xyz":
        click.echo(f"{f'MAE {axis}':<16}{m[f'mae_{axis}_mm']:>10.2f} mm")
    click.echo(f"{'err_alpha':<16}{m['err_alpha_deg']:>10.2f} deg")
    click.echo(f"{'err_pos':<16}{m['err_pos_mm']:>10.2f} mm")
