"""The ``o3dtrack`` command: parse options, call the library, write. Nothing else lives here."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from o3dtrack import __version__
from o3dtrack.errors import O3dTrackError


def main():
    """Entry point: every O3dTrackError becomes one line on stderr and exit status 1 (any other
    exception, a bug, one line and status 2; O3DTRACK_DEBUG=1 shows its traceback).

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
    except Exception as exc:  # a bug: one line, unless asked for the traceback
        import os

        if os.environ.get("O3DTRACK_DEBUG"):
            raise
        click.echo(f"o3dtrack: internal error: {type(exc).__name__}: {exc} (rerun with "
                   "O3DTRACK_DEBUG=1 for the traceback, and please report it)", err=True)
        sys.exit(2)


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


def _background_for(calib, arm):
    """The arm mask of a calibrated camera (its background subtractor, stored beside the
    calibration file, completed with the arm's zone), or None without a subtractor."""
    from o3dtrack.background import ArmMask, KMeansBackground

    path = calib.background_path()
    if path is None or not path.exists():
        return None
    return ArmMask.for_arm(KMeansBackground.load(path), arm, calib.cam2robot)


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
    from o3dtrack.background import KMeansBackground
    from o3dtrack.calibrate import calibrate_recordings, pose_error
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
    poses_deg = [_floats(p, 3, "--pose") for p in poses] or None
    calib = calibrate_recordings(recs, arm, poses_deg=poses_deg, background=model, frames=frames,
                                 max_residual=max_residual / 1000, camera=camera)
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
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def cloud(recordings, calibs, index, output, all_points, arm_path):
    """Bring a frame's cloud from each camera into the robot frame (the unified frame).

    With two or more cameras it prints how far each cloud lies from the others.
    """
    import numpy as np
    import open3d as o3d

    from o3dtrack.calibrate import Calibration
    from o3dtrack.cloud import arm_cloud, mean_distance, to_open3d
    from o3dtrack.io.recording import Recording
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    if len(calibs) != len(recordings):
        raise click.BadParameter(f"give one --calib per recording ({len(recordings)})",
                                 param_hint="--calib")
    clouds = []
    for rec_path, calib_path in zip(recordings, calibs):
        rec, calib = Recording(rec_path), Calibration.load(calib_path)
        if index >= len(rec):
            raise click.BadParameter(f"{rec_path} has {len(rec)} frames", param_hint="--frame")
        frame = rec.frame(index)
        model = None if all_points else _background_for(calib, arm)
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


@cli.group(invoke_without_command=True)
@click.option("--test", "test_path", type=click.Path(path_type=Path),
              help="Recording to time the stages on.")
@click.option("--calib", "calib_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Its camera's calibration (with the background subtractor beside it).")
@click.option("--model", "model_paths", multiple=True, type=click.Path(file_okay=False, path_type=Path),
              help="Model directories (graph and/or CNN); repeat for several.")
@click.option("--frames", type=click.IntRange(min=1), default=200, show_default=True)
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.pass_context
def bench(ctx, test_path, calib_path, model_paths, frames, arm_path):
    """Benchmarks that print tables, one thread.

    Without a subcommand: the paper's Table 4, mean ms per frame of each stage (frame read,
    background, point cloud, k-means, graph fit, correction, CNN, Kalman) for each model, and FPS.
    """
    if ctx.invoked_subcommand is not None:
        return
    if test_path is None or calib_path is None or not model_paths:
        click.echo(ctx.get_help())
        if test_path or calib_path or model_paths:
            raise click.UsageError("Table 4 needs --test, --calib and at least one --model")
        return
    from o3dtrack.bench import one_thread, stage_table
    from o3dtrack.io.recording import Recording
    from o3dtrack.pipeline import load_smoother, load_tracker, read_manifest
    from o3dtrack.robot import ArmModel

    one_thread()
    arm = ArmModel.load(arm_path)
    calib, background = _calibration_and_background(calib_path, arm)
    trackers = {}
    for path in model_paths:
        name = f"{read_manifest(path)['kind']}: {Path(path).name}"
        trackers[name] = (load_tracker(path, arm, calib.cam2robot, background), load_smoother(path))
    click.echo(stage_table(Recording(test_path), trackers, frames=frames))


@bench.command("background")
@click.argument("train", type=click.Path(path_type=Path))
@click.argument("test", type=click.Path(path_type=Path))
@click.option("--every", type=click.IntRange(min=1), default=3, show_default=True,
              help="Score every N-th test frame.")
@click.option("--calib", "calib_path", type=click.Path(dir_okay=False, path_type=Path),
              help="The camera's calibration: also score each subtractor completed with the "
                   "arm's zone above its base, holes filled (the mask the trackers use).")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def bench_background(train, test, every, calib_path, arm_path):
    """Background subtractors on a recording with ground-truth masks: arm-mask IoU, ms per frame.

    TRAIN fits each subtractor; TEST (a simulated recording, with masks/) scores it. Also times the
    point cloud made from the k-means mask.
    """
    from o3dtrack.background import ArmZone, KMeansBackground, MOG2Background
    from o3dtrack.bench import background_table
    from o3dtrack.calibrate import Calibration
    from o3dtrack.io.recording import Recording
    from o3dtrack.robot import ArmModel

    test_rec = Recording(test)
    if test_rec.mask_files is None:
        raise click.BadParameter(f"{test} has no masks/ to score against", param_hint="TEST")
    zone = None
    if calib_path is not None:
        zone = ArmZone.for_arm(ArmModel.load(arm_path), Calibration.load(calib_path).cam2robot)
        if zone is None:
            raise click.BadParameter("the arm description gives no base_mm", param_hint="--arm")
    models = {"k-means, grey + depth": KMeansBackground(),
              "k-means, grey only (the paper)": KMeansBackground(use_depth=False),
              "OpenCV MOG2, grey": MOG2Background()}
    click.echo(background_table(models, Recording(train), test_rec, every=every, zone=zone))


@bench.command("graph")
@click.option("--train", "train_path", required=True, type=click.Path(path_type=Path),
              help="Training recording (the grid run), with robot_state.csv.")
@click.option("--test", "test_path", required=True, type=click.Path(path_type=Path),
              help="Test recording (the squares run), with robot_state.csv.")
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The camera's calibration (with its background subtractor beside it).")
@click.option("--sweep-frames", type=click.IntRange(min=10), default=300, show_default=True,
              help="Table 2 uses the first N test frames.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def bench_graph(train_path, test_path, calib_path, sweep_frames, arm_path):
    """The graph tracker's tables: Table 2 (N_kmeans x N_graph: ms per frame and raw MAE, one
    thread) and the correction regressors (Fig. 7: Huber/Nyström, SGD, MLP) on the test run."""
    from o3dtrack.bench import correction_table, graph_sweep_table, one_thread
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    one_thread()
    (train_clouds, test_clouds), (train_truth, test_truth), _ = _training_clouds(
        [train_path, test_path], [calib_path, calib_path], "bench graph")
    n = min(sweep_frames, len(test_clouds))
    click.echo(f"Table 2: raw graph fit (no correction) on the first {n} frames of {test_path}\n")
    click.echo(graph_sweep_table(arm, test_clouds[:n], test_truth[:n]))
    click.echo(f"\nCorrection regressors (Fig. 7): fit on {train_path}, scored on {test_path}\n")
    click.echo(correction_table(arm, (train_clouds, train_truth), (test_clouds, test_truth)))


@cli.command()
@click.option("-o", "--output", default="demo_out", show_default=True,
              type=click.Path(file_okay=False, path_type=Path), help="Folder for everything it makes.")
@click.option("--quick", is_flag=True, help="Short runs and a short training: a first look in minutes.")
@click.option("--seed", type=int, default=0, show_default=True)
def demo(output, quick, seed):
    """The paper's experiment on simulated data, start to end, nothing to download.

    Simulates the training (grid), test (squares) and calibration runs for two cameras, fits the
    background subtractors, calibrates each camera, trains the graph models and the CNN, tracks
    the runs with both and smooths them, prints Table 3 and Table 4, and writes CSVs, plots,
    snapshots and report.txt into OUTPUT. Simulated runs already in OUTPUT are reused.
    """
    from o3dtrack.demo import PLANS, Demo

    _require_torch()
    plan = PLANS["quick" if quick else "full"]
    click.echo(f"o3dtrack demo{' --quick' if quick else ''}: about {plan.minutes} minutes on a "
               f"2-core machine; writing into {output}/")
    bars = _Bars()
    report = Demo(output, quick=quick, seed=seed, log=bars.write, progress=bars.new).run()
    bars.close()
    click.echo("\n" + report)
    click.echo(f"\nwrote {output}/report.txt, tracks/, plots/, snapshots/, models/, calib/")


class _Bars:
    """One tqdm bar at a time on stderr, for the demo's steps."""

    def __init__(self):
        self._bar = None

    def new(self, desc, total):
        from tqdm import tqdm

        self.close()
        self._bar = bar = tqdm(total=total, desc=desc, unit="frame" if "epoch" not in desc else "epoch",
                               file=sys.stderr, leave=False)

        def update(done):
            bar.n = min(done, total)
            bar.refresh()
        return update

    def write(self, line):
        from tqdm import tqdm

        tqdm.write(line, file=sys.stderr)

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None


@bench.command("cnn")
@click.option("--test", "test_path", required=True, type=click.Path(path_type=Path),
              help="Recording whose clouds are fed to the network.")
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--model", "model_path", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="A CNN model directory.")
@click.option("--frames", type=click.IntRange(min=3), default=100, show_default=True)
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def bench_cnn(test_path, calib_path, model_path, frames, arm_path):
    """The CNN's layers, one thread: native sparse layers, spconv with the same weights (if
    installed), and dense Conv3d at the network's patch size."""
    from o3dtrack.bench import cnn_table, one_thread
    from o3dtrack.cloud import arm_cloud
    from o3dtrack.io.recording import Recording
    from o3dtrack.robot import ArmModel

    _require_torch()
    from o3dtrack.cnn.train import load_cnn_model

    one_thread()
    arm = ArmModel.load(arm_path)
    calib, background = _calibration_and_background(calib_path, arm)
    net, coder, _ = load_cnn_model(model_path)
    rec = Recording(test_path)
    clouds = [arm_cloud(f, background.predict(f), calib.cam2robot)
              for f in (rec.frame(i) for i in range(min(frames, len(rec))))]
    click.echo(cnn_table(net, coder, [c for c in clouds if len(c) >= 80]))


def _calibration_and_background(calib_path, arm):
    from o3dtrack.calibrate import Calibration, CalibrationError

    calib = Calibration.load(calib_path)
    model = _background_for(calib, arm)
    if model is None:
        raise CalibrationError(f"{calib_path}: no background subtractor beside it; calibrate with "
                               "--background TRAINING_RECORDING first")
    return calib, model


@cli.group()
def train():
    """Train a model on a training recording (with its robot log)."""


def _training_clouds(train_paths, calib_paths, label, arm):
    """Clouds (robot frame), true angles and frame times of recordings, one calibration each."""
    from tqdm import tqdm

    from o3dtrack.io.recording import Recording
    from o3dtrack.pipeline import clouds_from_recording

    if len(calib_paths) != len(train_paths):
        raise click.BadParameter(f"give one --calib per --train ({len(train_paths)} recordings, "
                                 f"{len(calib_paths)} calibrations)", param_hint="--calib")
    clouds, truth, stamps = [], [], []
    for train_path, calib_path in zip(train_paths, calib_paths):
        calib, background = _calibration_and_background(calib_path, arm)
        rec = Recording(train_path)
        with tqdm(total=len(rec), desc=f"{label}: clouds of {rec.path.name}", unit="frame",
                  file=sys.stderr) as bar:
            c, angles, _ = clouds_from_recording(rec, calib.cam2robot, background,
                                                 progress=lambda done: bar.update(done - bar.n))
        clouds.append(c)
        truth.append(angles)
        stamps.append(rec.timestamps)
    return clouds, truth, stamps


@train.command("graph")
@click.option("--train", "train_path", required=True, type=click.Path(path_type=Path),
              help="Training recording (the grid run), with robot_state.csv.")
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The camera's calibration (with its background subtractor beside it).")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Model directory to write.")
@click.option("--n-kmeans", type=click.IntRange(min=4), default=40, show_default=True)
@click.option("--n-graph", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--correction", type=click.Choice(["huber", "sgd", "mlp"]), default="huber",
              show_default=True, help="Regressor that corrects the fit (huber = Huber on Nyström features).")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def train_graph_command(train_path, calib_path, output, n_kmeans, n_graph, correction, arm_path):
    """Fit the skeleton graph over the training run and learn its correction."""
    from tqdm import tqdm

    from o3dtrack.pipeline import save_graph_model, train_graph
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    (clouds,), (truth,), (stamps,) = _training_clouds([train_path], [calib_path], "train graph", arm)
    with tqdm(total=len(clouds), desc="train graph: fit", unit="frame", file=sys.stderr) as bar:
        tracker, metrics = train_graph(clouds, truth, arm, correction=correction, timestamps=stamps,
                                       config={"n_kmeans": n_kmeans, "n_graph": n_graph},
                                       progress=lambda done: bar.update(done - bar.n))
    save_graph_model(output, tracker, training={"recording": str(train_path),
                                                "calibration": str(calib_path), **metrics})
    click.echo(f"{output}: trained on {metrics['frames']} frames; training MAE per angle "
               f"{metrics['train_mae_deg_raw']} deg raw, {metrics['train_mae_deg_corrected']} deg "
               "corrected")


@train.command("cnn")
@click.option("--train", "train_paths", required=True, multiple=True, type=click.Path(path_type=Path),
              help="Training recording with robot_state.csv; repeat for several cameras (clouds "
                   "are in the robot frame, so one network serves them all).")
@click.option("--calib", "calib_paths", required=True, multiple=True,
              type=click.Path(dir_okay=False, path_type=Path),
              help="Calibration of each --train recording, in the same order.")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Model directory to write.")
@click.option("--epochs", type=click.IntRange(min=1), default=30, show_default=True)
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
              help="Use every N-th training frame.")
@click.option("--max-minutes", type=click.FloatRange(min=0, min_open=True), default=15.0,
              show_default=True, help="Stop after this long and keep the best weights.")
@click.option("--batch-size", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=2e-3, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--patch", type=click.Choice(["2", "4", "8", "16"]), default=None,
              help="Footprint (voxels) of the first strided conv, the finest level the network "
                   "sees.  [default: 8]")
@click.option("--channels", default=None,
              help="Comma-separated widths of the stages, log2(16 / patch) + 3 of them.  "
                   "[default: 16,32,48,32 for patch 8; 16,32,64,96,32 for patch 4]")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def train_cnn_command(train_paths, calib_paths, output, epochs, every, max_minutes, batch_size, lr,
                      seed, patch, channels, arm_path):
    """Train the sparse 3D CNN on 1 mm voxels of the arm cloud (80/20 split, early stopping).

    Ctrl-C stops training and keeps the best weights so far.
    """
    import numpy as np

    from o3dtrack.robot import ArmModel

    _require_torch()
    from o3dtrack.cnn.network import WIDTHS, check_widths
    from o3dtrack.cnn.train import TrainConfig, save_cnn_model

    network = {}
    if patch is not None:
        network["patch"] = int(patch)
        network["channels"] = WIDTHS.get(int(patch), ())
    if channels is not None:
        try:
            network["channels"] = tuple(int(c) for c in channels.split(","))
        except ValueError:
            raise click.BadParameter(f"expected comma-separated integers, got {channels!r}",
                                     param_hint="--channels") from None
    config = TrainConfig(epochs=epochs, max_minutes=max_minutes, batch_size=batch_size, lr=lr,
                         seed=seed, **network)
    try:  # before the clouds, which take minutes
        check_widths(config.channels, config.patch)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--channels") from None
    arm = ArmModel.load(arm_path)
    clouds, truth, stamps = _training_clouds(train_paths, calib_paths, "train cnn", arm)
    use = [np.flatnonzero(np.isfinite(t).all(axis=1) & np.array([len(c) > 0 for c in cs]))[::every]
           for cs, t in zip(clouds, truth)]
    all_clouds = [cs[i] for cs, idx in zip(clouds, use) for i in idx]
    all_truth = np.concatenate([t[idx] for t, idx in zip(truth, use)])
    result = _train_with_bar(all_clouds, all_truth, arm, config)
    training = {"recordings": [str(p) for p in train_paths],
                "calibrations": [str(p) for p in calib_paths], "frames": len(all_clouds)}
    save_cnn_model(output, result, config, training)
    _fit_cnn_smoother(output, result, clouds[0], stamps[0])
    click.echo(f"{output}: {result.stopped}; best epoch {result.best_epoch}, validation MAE per "
               f"angle {result.best_val_mae_deg} deg")


def _fit_cnn_smoother(output, result, clouds, stamps):
    """Fit the model's Kalman smoother by EM on its predictions over the training run."""
    from o3dtrack.pipeline import SMOOTHER, fit_cnn_smoother

    click.echo("train cnn: fitting the Kalman smoother on the training predictions ...", err=True)
    fit_cnn_smoother(result.net, result.coder, clouds, stamps).save(Path(output) / SMOOTHER)


def _require_torch():
    try:
        import torch  # noqa: F401
    except ImportError:
        raise click.ClickException("the CNN needs torch: pip install 'o3dtrack[cnn]' (install the "
                                   "torch wheel you want first, e.g. the CPU one)") from None


def _train_with_bar(clouds, truth, arm, config):
    from tqdm import tqdm

    from o3dtrack.cnn.train import train_cnn

    bar = tqdm(total=config.epochs, desc="train cnn", unit="epoch", file=sys.stderr)

    def progress(epoch, step, steps, loss, planned):
        bar.total = planned  # the schedule, cut to what the time limit allows
        bar.n = epoch + step / steps
        bar.set_postfix_str(f"loss {loss:.4f}", refresh=False)
        bar.refresh()

    with bar:
        return train_cnn(clouds, truth, arm, config=config, progress=progress,
                         log=lambda line: bar.write(line, file=sys.stderr))


@cli.command()
@click.argument("source")
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The camera's calibration (its background subtractor beside it).")
@click.option("--model", "model_path", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="A model directory: graph (train graph) or CNN (train cnn).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output CSV (SPEC), one row per frame, flushed as it goes.")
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
@click.option("--size", type=click.Choice(["640x480", "848x480"]), default="640x480", show_default=True,
              help="Depth mode of a live camera.")
@click.option("--fps", type=click.IntRange(min=6, max=90), default=30, show_default=True,
              help="Frame rate of a live camera.")
@click.option("--cnn-backend", type=click.Choice(["native", "spconv"]), default="native",
              show_default=True, help="Sparse layers for a CNN model: o3dtrack's own or spconv's.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def track(source, calib_path, model_path, output, smooth, json_lines, snapshots, every, max_frames,
          size, fps, cnn_backend, arm_path):
    """Track the arm in SOURCE and write the SPEC CSV.

    SOURCE is a recording folder, a RealSense .bag (ROS1) or .db3 (ROS2) file, or
    realsense[:SERIAL] for a live camera. A frame that cannot be read or holds no arm is a row with
    a status; the stream goes on. Ctrl-C stops; every row written stays.
    """
    from o3dtrack.io.sources import open_source
    from o3dtrack.pipeline import load_smoother, load_tracker
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    calib, background = _calibration_and_background(calib_path, arm)
    tracker = load_tracker(model_path, arm, calib.cam2robot, background, cnn_backend=cnn_backend)
    smoother = load_smoother(model_path) if smooth != "none" else None
    if smooth in ("offline", "online") and smoother is None:
        raise click.ClickException(f"{model_path} has no Kalman smoother (kalman.json); "
                                   "retrain it or use --smooth none")
    width, height = (int(v) for v in size.split("x"))
    with open_source(source, width=width, height=height, fps=fps) as src:
        mode = "none" if smoother is None else smooth
        if mode == "auto":
            mode = "online" if src.live else "offline"
        _track_stream(src, tracker, arm, output, smoother, mode, json_lines, snapshots, every,
                      max_frames)


def _track_stream(src, tracker, arm, output, smoother, mode, json_lines, snapshots, every,
                  max_frames):
    import json
    import time

    import numpy as np

    from tqdm import tqdm

    from o3dtrack.io.output import TrackWriter, rewrite_track
    from o3dtrack.io.sources import BadFrame
    from o3dtrack.pipeline import TrackResult, filtered, smoothed

    online = smoother.online() if mode in ("online", "offline") else None
    renderer = None
    if snapshots is not None:
        from o3dtrack.render import SnapshotRenderer, skeleton_points

        renderer = SnapshotRenderer()
    rows, counts = [], {}
    total = src.length if max_frames is None or src.length is None else min(src.length, max_frames)
    started = time.perf_counter()
    with TrackWriter(output) as writer, tqdm(total=total, desc="track", unit="frame",
                                             file=sys.stderr, disable=src.live) as bar:
        for n, item in enumerate(src):
            if max_frames is not None and n >= max_frames:
                break
            if isinstance(item, BadFrame):
                click.echo(f"o3dtrack: frame {item.index}: {item.reason}", err=True)
                raw, points, index, stamp = TrackResult("bad_frame"), None, item.index, item.timestamp
            else:
                index, stamp = item.index, item.timestamp
                if not (item.depth > 0).any():
                    raw, points = TrackResult("no_depth"), None
                else:
                    points = tracker.cloud(item)
                    raw = tracker.estimate(points)
            stamp_ok = stamp if np.isfinite(stamp) else None
            result = filtered(raw, online, arm, stamp_ok) if online is not None else raw
            writer.write(index, stamp, result)
            rows.append((index, stamp, raw))
            counts[result.status] = counts.get(result.status, 0) + 1
            if json_lines:
                click.echo(json.dumps(writer.row_dict(index, stamp, result)))
            if renderer is not None and n % every == 0 and points is not None:
                skeleton = skeleton_points(arm, result.angles) if result.status == "ok" else None
                renderer.render(points, skeleton, Path(snapshots) / f"{index:05d}.png")
            bar.update(1)
            if src.live and n % 30 == 29:
                rate = (n + 1) / (time.perf_counter() - started)
                click.echo(f"\rtrack: {n + 1} frames, {rate:.1f} FPS", err=True, nl=False)
    if renderer is not None:
        renderer.close()
    if src.ended:
        click.echo(f"o3dtrack: {src.ended}; the {len(rows)} rows before it are in {output}", err=True)
    if mode == "offline" and rows:
        stamps = np.array([t for _, t, _ in rows], dtype=float)
        final = smoothed([r for _, _, r in rows], smoother, arm,
                         stamps if np.isfinite(stamps).all() else None)
        rewrite_track(output, [(i, t, r) for (i, t, _), r in zip(rows, final)])
    rate = len(rows) / max(time.perf_counter() - started, 1e-9)
    summary = ", ".join(f"{k} {v}" for k, v in counts.items())
    click.echo(f"{output}: {len(rows)} frames ({summary}), {rate:.1f} FPS, smoothing {mode}",
               err=json_lines)


@cli.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--model", "model_path", type=click.Path(file_okay=False, path_type=Path),
              help="Draw this model's estimate of the frame (graph or CNN).")
@click.option("--logged", is_flag=True, help="Draw the robot log's state at the frame instead.")
@click.option("--frame", "index", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="PNG to write.")
@click.option("--size", default="800x600", show_default=True, help="Image size, WxH.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def snapshot(recording, calib_path, model_path, logged, index, output, size, arm_path):
    """Render one frame headless: its arm cloud in the robot frame and the skeleton over it."""
    import numpy as np

    from o3dtrack.cloud import arm_cloud
    from o3dtrack.io.recording import Recording
    from o3dtrack.pipeline import load_tracker
    from o3dtrack.render import SnapshotRenderer, skeleton_points
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    calib, background = _calibration_and_background(calib_path, arm)
    rec = Recording(recording)
    if index >= len(rec):
        raise click.BadParameter(f"{recording} has {len(rec)} frames", param_hint="--frame")
    frame = rec.frame(index)
    points = arm_cloud(frame, background.predict(frame), calib.cam2robot)
    angles = None
    if logged:
        truth, inside = rec.state_at()
        if not inside[index]:
            raise click.ClickException(f"{recording}: no robot state at frame {index}")
        angles = np.radians(truth[index])
    elif model_path is not None:
        result = load_tracker(model_path, arm, calib.cam2robot, background).estimate(points)
        if result.status != "ok":
            click.echo(f"o3dtrack: frame {index}: {result.status}; drawing the cloud only", err=True)
        angles = result.angles
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WxH, got {size!r}", param_hint="--size") from None
    with SnapshotRenderer(width, height) as renderer:
        renderer.render(points, None if angles is None else skeleton_points(arm, angles), output)
    click.echo(f"wrote {output} ({len(points)} points"
               + ("" if angles is None else ", angles " + ", ".join(f"{a:.1f}" for a in np.degrees(angles)) + " deg") + ")")


@cli.command()
@click.argument("track_csv", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--truth", type=click.Path(path_type=Path),
              help="The recording tracked, with robot_state.csv, to plot against.")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the PNGs.")
@click.option("--title", default="", help="Title prefix of the plots.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def plot(track_csv, truth, output, title, arm_path):
    """Angles and tool positions against time, and the 3D tool trajectory (Fig. 9-16)."""
    from o3dtrack.io.output import read_track
    from o3dtrack.plots import plot_run

    _, stamps, angles, tool, ok = read_track(track_csv)
    truth_deg = truth_tool = None
    if truth is not None:
        truth_deg, truth_tool = _truth_at(truth, stamps, arm_path)
    for path in plot_run(output, stamps, angles, tool, truth_deg, truth_tool, title=title):
        click.echo(f"wrote {path}")


def _truth_at(recording, stamps, arm_path):
    """The robot log at ``stamps``: angles (n, 3) deg and tool (n, 3) mm, NaN outside the log."""
    from o3dtrack.io.recording import Recording
    from o3dtrack.metrics import tool_mm_from_deg
    from o3dtrack.robot import ArmModel

    arm = ArmModel.load(arm_path)
    truth_deg, _ = Recording(recording).state_at(stamps)
    return truth_deg, tool_mm_from_deg(arm, truth_deg)


@cli.command()
@click.argument("track_csv", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--truth", required=True, type=click.Path(path_type=Path),
              help="The recording tracked, with robot_state.csv.")
@click.option("--arm", "arm_path", type=click.Path(dir_okay=False, exists=True, path_type=Path))
def evaluate(track_csv, truth, arm_path):
    """Compare a tracker CSV with the robot log: the paper's Table 3 metrics."""
    import numpy as np

    from o3dtrack.io.output import read_track
    from o3dtrack.metrics import tracking_errors

    _, stamps, angles, tool, ok = read_track(track_csv)
    truth_deg, truth_tool = _truth_at(truth, stamps, arm_path)
    m = tracking_errors(angles, truth_deg, tool, truth_tool, ok & np.isfinite(truth_deg).all(axis=1))
    click.echo(f"{'frames':<16}{m['frames']:>10}   misses (status not ok) {m['misses']}")
    for j in range(3):
        click.echo(f"{f'MAE alpha{j}':<16}{m[f'mae_alpha{j}_deg']:>10.2f} deg")
    for axis in "xyz":
        click.echo(f"{f'MAE {axis}':<16}{m[f'mae_{axis}_mm']:>10.2f} mm")
    click.echo(f"{'err_alpha':<16}{m['err_alpha_deg']:>10.2f} deg")
    click.echo(f"{'err_pos':<16}{m['err_pos_mm']:>10.2f} mm")
