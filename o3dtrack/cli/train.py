"""``o3dtrack train graph``, ``o3dtrack train cnn`` and ``o3dtrack train monitor``."""

from pathlib import Path

import click

from o3dtrack.cli.options import (
    StepBars,
    arm_option,
    bar,
    calib_option,
    check_pairs,
    info,
    output_option,
    updater,
)


@click.group("train")
def command():
    """Train a model on a training recording (with its robot log), and the monitor's errors on a
    normal run."""


def _runs(train_paths, calib_paths, arm, label):
    """The calibrated cameras and their training runs (``o3dtrack.tracking.chain.training_runs``),
    with a bar per recording and the frames not trained on told on stderr."""
    from o3dtrack.tracking.chain import training_runs
    from o3dtrack.vision.camera import Camera

    check_pairs(train_paths, calib_paths, "--train recording")
    cameras = [Camera.load(c, arm) for c in calib_paths]  # a bad calibration fails before minutes
    with StepBars(label) as progress:
        runs = training_runs(train_paths, cameras, arm, progress=progress, log=info)
    return cameras, runs


def _report_matches(train_paths, matched, frames):
    for path, count in zip(train_paths[1:], matched):
        info(f"{path}: {count} of {frames} frames of {train_paths[0]} matched in time")


@command.command("graph")
@click.option("--train", "train_paths", required=True, multiple=True,
              type=click.Path(path_type=Path),
              help="Training recording (the grid run), with robot_state.csv. Repeat for the "
                   "cameras of one rig recording the same run: the model then tracks their "
                   "clouds fused (track with several sources).")
@calib_option(multiple=True)
@output_option(folder=True, help="Model directory to write.")
@click.option("--n-kmeans", type=click.IntRange(min=4), default=40, show_default=True,
              help="Centres each frame's arm cloud is reduced to by k-means before the graph is "
                   "fitted to it (the paper: 20, 40, 60).")
@click.option("--n-graph", type=click.IntRange(min=1), default=4, show_default=True,
              help="Points spaced along each skeleton edge, besides its nodes, in the graph "
                   "fitted to the cloud (the paper: 3 to 6).")
@click.option("--surface-samples", type=click.IntRange(min=8), default=None,
              help="Samples of each link's learned surface the fit scores against the cloud: "
                   "fewer fit faster and err more. Default: the fitter's "
                   "(o3dtrack.estimators.graphfit.SURFACE_SAMPLES).")
@click.option("--correction", type=click.Choice(["huber", "sgd", "mlp"]), default="huber",
              show_default=True,
              help="Regressor that corrects the fit (huber = Huber on Nyström features).")
@click.option("--shape", type=click.Choice(["learn", "tubes", "mesh"]), default="learn",
              show_default=True,
              help="learn: the arm's surface as the camera saw it over the training run (saved "
                   "in the model), starting from a URDF arm's meshes where --arm is one; tubes: "
                   "the arm file's link tubes; mesh: a URDF arm's meshes as they are.")
@arm_option
def graph(train_paths, calib, output, n_kmeans, n_graph, surface_samples, correction, shape,
          arm):
    """Learn the arm's shape, fit the graph over the training run and learn its correction.

    With several --train recordings (one per camera of a rig, the same run), the shape is
    learned from each camera's clouds and the graph fitted to their clouds fused frame by frame.
    """
    from o3dtrack.tracking.chain import train_graph
    from o3dtrack.tracking.models import MEMBERS

    cameras, runs = _runs(train_paths, calib, arm, "train graph")
    samples = {} if surface_samples is None else {"surface_samples": surface_samples}
    with bar("train graph: fit", len(runs[0].clouds)) as b:
        model = train_graph(runs, cameras, arm, n_kmeans=n_kmeans, n_graph=n_graph,
                            correction=correction, shape=shape, **samples, progress=updater(b),
                            log=lambda line: b.set_description_str(f"train graph: {line}"))
    if len(runs) > 1:
        _report_matches(train_paths, model.metrics_["matched_frames"], len(runs[0].recording))
    training = {"recording": str(train_paths[0]), "calibration": str(calib[0])}
    if len(runs) > 1:
        training = {"recordings": [str(p) for p in train_paths],
                    "calibrations": [str(c) for c in calib], "fused": True}
    model.save(output, training=training)
    m = model.metrics_
    click.echo(f"{output}: trained on {m['frames']} frames; training MAE per angle "
               f"{m['train_mae_deg_raw']} deg raw, {m['train_mae_deg_corrected']} deg corrected")
    if model.error_map_ is not None:
        click.echo(model.error_map_.describe())
    if model.members_:
        click.echo(f"with a model per camera ({MEMBERS}/0-{len(model.members_) - 1}); the "
                   f"estimates combined: {m['train_mae_deg_combined']} deg")


def _epoch_bar():
    """A bar over training steps that shows the epoch as a whole number and the loss; a
    training that starts after another starts it again."""
    progress_bar = bar("train cnn", unit="step")

    def progress(epoch, step, steps, loss, planned):
        done = epoch * steps + step
        if done < progress_bar.n:
            progress_bar.reset()
        progress_bar.total = planned * steps  # the schedule, cut to what the time limit allows
        progress_bar.update(done - progress_bar.n)
        progress_bar.set_postfix_str(f"epoch {epoch + 1}/{planned}, loss {loss:.4f}",
                                     refresh=False)
    return progress_bar, progress


@command.command("cnn")
@click.option("--train", "train_paths", required=True, multiple=True,
              type=click.Path(path_type=Path),
              help="Training recording with robot_state.csv; repeat for several cameras (clouds "
                   "are in the robot frame, so one network serves them all).")
@calib_option(multiple=True, help="Calibration of each --train recording, in the same order.")
@output_option(folder=True, help="Model directory to write.")
@click.option("--epochs", type=click.IntRange(min=1), default=30, show_default=True,
              help="Passes over the training frames, the learning-rate schedule's length; "
                   "early stopping or --max-minutes may end training sooner (the time limit "
                   "also shortens the schedule).")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
              help="Use every N-th training frame.")
@click.option("--max-minutes", type=click.FloatRange(min=0, min_open=True), default=15.0,
              show_default=True, help="Stop after this long and keep the best weights.")
@click.option("--batch-size", type=click.IntRange(min=1), default=16, show_default=True,
              help="Training clouds (each a random augmented draw) per optimiser step.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=2e-3, show_default=True,
              help="The one-cycle schedule's peak learning rate (with --fused, the fused "
                   "network's is a quarter of it).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seeds the network's initial weights, the order of the training frames and "
                   "the augmentation's random draws.")
@click.option("--patch", type=click.Choice(["2", "4", "8", "16"]), default=None,
              help="Footprint (voxels) of the first strided conv, the finest level the network "
                   "sees.  [default: 8]")
@click.option("--channels", default=None,
              help="Comma-separated widths of the stages, log2(16 / patch) + 3 of them.  "
                   "[default: 16,32,48,32 for patch 8; 16,32,64,96,32 for patch 4]")
@click.option("--bend-deg", type=click.FloatRange(min=0, max=30),
              help="Bend 70% of the training draws at the shoulder and the elbow by up to this "
                   "much, each point carried with its link of an arm shape learned from the "
                   "clouds, so that the network also sees poses between the run's; 0: none.  "
                   "[default: twice how far a pose in the run's range lies from the nearest "
                   "of its poses, measured]")
@click.option("--fused", is_flag=True,
              help="The --train recordings are one run seen by the cameras of one rig: train a "
                   "network on their clouds fused frame by frame (track with several sources) "
                   "after the network of the cameras' own clouds, which the fused tracker runs "
                   "on each camera to combine their estimates. The fused network starts from "
                   "that one, at a quarter of --lr. Two trainings, each up to --max-minutes.")
@arm_option
def cnn(train_paths, calib, output, epochs, every, max_minutes, batch_size, lr, seed, patch,
        channels, bend_deg, fused, arm):
    """Train the sparse 3D CNN on 1 mm voxels of the arm cloud (80/20 split, early stopping).

    Ctrl-C stops training and keeps the best weights so far (with --fused: during the
    fused network's training; before it, nothing is written).
    """
    from o3dtrack.estimators.cnn.network import WIDTHS, check_widths
    from o3dtrack.estimators.cnn.train import TrainConfig
    from o3dtrack.tracking.chain import train_cnn
    from o3dtrack.tracking.models import MEMBERS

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
                         seed=seed, bend_deg=bend_deg, **network)
    try:  # before the clouds, which take minutes
        check_widths(config.channels, config.patch)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--channels") from None
    if fused and len(train_paths) < 2:
        raise click.BadParameter("--fused needs two or more --train recordings",
                                 param_hint="--fused")
    cameras, runs = _runs(train_paths, calib, arm, "train cnn")
    progress_bar, progress = _epoch_bar()
    with progress_bar:
        trained = train_cnn(runs, cameras, arm, config, every=every, fused=fused,
                            smoother=not fused, progress=progress,
                            log=info)
    model = trained.model
    training = {"recordings": [str(p) for p in train_paths],
                "calibrations": [str(p) for p in calib], "frames": trained.frames, "fused": fused}
    if fused:
        _report_matches(train_paths, model.training_["matched_frames"], len(runs[0].recording))
    model.save(output, training=training)
    if fused:
        click.echo(f"with the network of the cameras' own clouds as a member per camera "
                   f"({MEMBERS}/0-{len(model.members_) - 1}); the fused tracker combines "
                   "their estimates with its own")
    t = model.training_
    click.echo(f"{output}: {t['stopped']}; best epoch {t['best_epoch']}, validation MAE per "
               f"angle {t['best_val_mae_deg']} deg")


@command.command("monitor")
@click.option("--model", "model_path", required=True,
              type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="The model directory the monitor will watch with (updated in place).")
@click.option("--run", "run_paths", required=True, multiple=True, type=click.Path(path_type=Path),
              help="A normal run (no fault) with its robot_state.csv, not the model's training "
                   "run; repeat with each camera's recording of it for a fused model.")
@calib_option(multiple=True, help="Calibration of each --run recording, in order.")
@arm_option
def monitor(model_path, run_paths, calib, arm):
    """Learn the error the monitor expects of MODEL from a normal run it was not trained on.

    Tracks the run, compares each trusted estimate with the robot's log, and learns how far off
    the model is at each pose and fit residual; the monitor's sequential test weighs each frame
    against that (the model's held_out_errors.npz is replaced; a model holds those of the parts
    of its training run until then). A run of the motions the arm will make, a few minutes
    long, gives the monitor's alarms on such runs their footing.
    """
    from o3dtrack.cli.track import load_tracker
    from o3dtrack.io.recording import Recording
    from o3dtrack.tracking.chain import calibrate_monitor, normal_run_errors
    from o3dtrack.tracking.models import replace_error_scale

    check_pairs(run_paths, calib, "--run recording")
    _, tracker = load_tracker(model_path, calib, arm, "native", "none")
    recordings = [Recording(p) for p in run_paths]
    with bar("train monitor: track", len(recordings[0])) as b:
        errors = normal_run_errors(tracker, recordings, arm, progress=updater(b))
    scale = calibrate_monitor([errors], arm)
    replace_error_scale(model_path, scale, {"recordings": [str(p) for p in run_paths],
                                            "frames": int(len(errors[0]))})
    click.echo(f"{model_path}: the monitor's errors learned from {len(errors[0])} frames of "
               f"{run_paths[0]}: {scale.describe()}")
