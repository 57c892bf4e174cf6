"""``o3dtrack bench`` and its tables: Table 4 (alone), ``background``, ``graph``, ``cnn``,
``monitor``."""

from pathlib import Path

import click
import numpy as np

from o3dtrack.cli.options import (
    StepBars,
    arm_option,
    calib_option,
    clouds_with_bar,
    info,
    model_option,
    nats_option,
    output_option,
    prepare_output,
    thresholds_option,
)


def _tracker(model_path, camera, arm):
    from o3dtrack.tracking.models import load_model
    from o3dtrack.tracking.trackers import make_tracker

    return make_tracker(load_model(model_path, arm), camera)


def _trackers(models, calib, arm):
    """One tracker per model directory for the camera of ``calib``, named by kind and folder."""
    from o3dtrack.vision.camera import Camera

    camera = Camera.load(calib, arm)
    trackers = {}
    for path in models:
        tracker = _tracker(path, camera, arm)
        trackers[f"{tracker.model.kind}: {path.name}"] = tracker
    return trackers


@click.group("bench", invoke_without_command=True)
@click.option("--test", "test_path", type=click.Path(path_type=Path),
              help="Recording to time the stages on.")
@calib_option(required=False)
@model_option(multiple=True, required=False,
              help="Model directories (graph and/or CNN); repeat for several.")
@click.option("--frames", type=click.IntRange(min=1), default=200, show_default=True,
              help="Frames of --test timed, from its start.")
@arm_option
@click.pass_context
def command(ctx, test_path, calib, model, frames, arm):
    """Benchmarks that print tables, one thread.

    Without a subcommand: the paper's Table 4, mean ms per frame of each stage (frame read,
    background, point cloud, k-means, graph fit, correction, CNN, Kalman) for each model, and FPS;
    also the depth PNG's decode, the part of the frame read that depends on the PNG writer.
    """
    if ctx.invoked_subcommand is not None:
        return
    if test_path is None or calib is None or not model:
        click.echo(ctx.get_help())
        if test_path or calib or model:
            raise click.UsageError("Table 4 needs --test, --calib and at least one --model")
        return
    from o3dtrack.experiments.bench import one_thread, stage_table
    from o3dtrack.io.recording import Recording

    one_thread()
    table = stage_table(Recording(test_path), _trackers(model, calib, arm), frames=frames)
    click.echo(f"{table.text()}\n\n{table.note}")


@command.command("background")
@click.argument("train", type=click.Path(path_type=Path))
@click.argument("test", type=click.Path(path_type=Path))
@click.option("--every", type=click.IntRange(min=1), default=3, show_default=True,
              help="Score every N-th test frame.")
@calib_option(required=False,
              help="The camera's calibration: also score each subtractor completed with the "
                   "arm's zone above its base, holes filled (the mask the trackers use).")
@arm_option
def background(train, test, every, calib, arm):
    """Background subtractors on a recording with ground-truth masks: arm-mask IoU, ms per frame.

    TRAIN fits each subtractor; TEST (a simulated recording, with masks/) scores it. Also times the
    point cloud made from the k-means mask.
    """
    from o3dtrack.experiments.bench import background_table
    from o3dtrack.io.recording import Recording
    from o3dtrack.vision.background import ArmReach, ArmZone, KMeansBackground, MOG2Background
    from o3dtrack.vision.calibration import Calibration

    test_rec = Recording(test)
    if test_rec.mask_files is None:
        raise click.BadParameter(f"{test} has no masks/ to score against", param_hint="TEST")
    zone = reach = None
    if calib is not None:
        cam2robot = Calibration.load(calib).cam2robot
        zone, reach = ArmZone.for_arm(arm, cam2robot), ArmReach.for_arm(arm, cam2robot)
        if zone is None:
            raise click.BadParameter("the arm description gives no base_mm", param_hint="--arm")
    models = {"k-means, grey + depth": KMeansBackground(),
              "k-means, grey only (the paper)": KMeansBackground(use_depth=False),
              "OpenCV MOG2, grey": MOG2Background()}
    click.echo(background_table(models, Recording(train), test_rec, every=every, zone=zone,
                                reach=reach))


@command.command("graph")
@click.option("--train", "train_path", required=True, type=click.Path(path_type=Path),
              help="Training recording (the grid run), with robot_state.csv.")
@click.option("--test", "test_path", required=True, type=click.Path(path_type=Path),
              help="Test recording (the squares run), with robot_state.csv.")
@calib_option()
@click.option("--sweep-frames", type=click.IntRange(min=10), default=300, show_default=True,
              help="Table 2 uses the first N test frames.")
@click.option("--baseline", type=click.Choice(["paper"]), default=None,
              help="Also compare o3dtrack's graph tracker (learned shape) with the paper's own "
                   "method (KMeans, free nodes, Powell), trained and tested on the same clouds.")
@arm_option
def graph(train_path, test_path, calib, sweep_frames, baseline, arm):
    """The graph tracker's tables: Table 2 (N_kmeans x N_graph: ms per frame and raw MAE, one
    thread) and the correction regressors (Fig. 7: Huber/Nyström, SGD, MLP) on the test run.

    With --baseline paper, then: o3dtrack's tracker against the paper's method on the same
    clouds, speed and accuracy side by side (the paper's Powell fit takes some 50 ms a frame,
    so the training run takes minutes)."""
    from o3dtrack.experiments.bench import correction_table, graph_sweep_table, one_thread
    from o3dtrack.io.recording import Recording
    from o3dtrack.vision.camera import Camera

    one_thread()
    camera = Camera.load(calib, arm)
    train = clouds_with_bar(Recording(train_path), camera, "bench graph")
    test_clouds, test_truth = test = clouds_with_bar(Recording(test_path), camera, "bench graph")
    n = min(sweep_frames, len(test_clouds))
    click.echo(f"Table 2: raw graph fit (no correction) on the first {n} frames of {test_path}\n")
    click.echo(graph_sweep_table(arm, test_clouds[:n], test_truth[:n]))
    click.echo(f"\nCorrection regressors (Fig. 7): fit on {train_path}, scored on {test_path}\n")
    click.echo(correction_table(arm, train, test))
    if baseline == "paper":
        from o3dtrack.experiments.bench import baseline_table

        with StepBars("bench graph") as progress:
            table = baseline_table(arm, train, test, camera.cam2robot[:3, 3], progress=progress)
        click.echo(f"\no3dtrack against the paper's graph method: trained on {train_path}, "
                   f"tested on {test_path}\n")
        click.echo(table)


@command.command("cnn")
@click.option("--test", "test_path", required=True, type=click.Path(path_type=Path),
              help="Recording whose clouds are fed to the network.")
@calib_option()
@model_option(help="A CNN model directory.")
@click.option("--frames", type=click.IntRange(min=3), default=100, show_default=True,
              help="Frames of --test whose clouds are timed, from its start.")
@arm_option
def cnn(test_path, calib, model, frames, arm):
    """The CNN's layers, one thread: native sparse layers, spconv with the same weights (if
    installed), and dense Conv3d at the network's patch size."""
    from o3dtrack.experiments.bench import cnn_table, one_thread
    from o3dtrack.io.recording import Recording
    from o3dtrack.tracking.models import CnnModel
    from o3dtrack.vision.camera import Camera
    from o3dtrack.vision.cloud import MIN_ARM_POINTS

    one_thread()
    fitted = CnnModel.load(model, arm)
    camera = Camera.load(calib, arm)
    rec = Recording(test_path)
    clouds = [camera.cloud(rec.frame(i)) for i in range(min(frames, len(rec)))]
    click.echo(cnn_table(fitted.net_, fitted.coder_, [c for c in clouds if len(c) >= MIN_ARM_POINTS]))


def _played(help):
    """The options of a benchmark that plays a recording's frames to some models: --test (with
    ``help``), --calib, --model (repeatable)."""
    def decorate(function):
        for option in reversed([
                click.option("--test", "test_path", required=True,
                             type=click.Path(path_type=Path), help=help),
                calib_option(),
                model_option(multiple=True, help="A model directory; repeat to compare models.")]):
            function = option(function)
        return function
    return decorate


@command.command("live")
@_played("Recording whose frames play as a live camera's.")
@click.option("--fps", type=click.FloatRange(min=1), default=90.0, show_default=True,
              help="The rate the frames are offered at.")
@click.option("--seconds", type=click.FloatRange(min=1), default=60.0, show_default=True,
              help="How long the frames are offered for, per model and queue.")
@click.option("--core", type=click.IntRange(min=0), default=0, show_default=True,
              help="The CPU the whole benchmark runs on.")
@click.option("--queue", "queues", type=click.IntRange(min=1), multiple=True,
              help="Frames the camera's queue holds; repeat to compare [default: 1, the SDK "
                   "pipeline's own, and 4, a live source's].")
@arm_option
def live(test_path, calib, model, fps, seconds, core, queues, arm):
    """A live camera's pace on one core: frames offered at --fps for --seconds into a camera's
    frame queue, each tracker keeping up or the queue dropping its oldest frames."""
    import os

    from o3dtrack.experiments.bench import live_table, one_thread
    from o3dtrack.io.recording import Recording

    if core not in os.sched_getaffinity(0):
        raise click.BadParameter(f"CPU {core} is not available to this process "
                                 f"(available: {sorted(os.sched_getaffinity(0))})", param_hint="--core")
    one_thread()
    trackers = _trackers(model, calib, arm)
    click.echo(live_table(Recording(test_path), trackers, fps=fps, seconds=seconds, core=core,
                          queues=queues))


@command.command("soak")
@_played("Recording whose frames are looped for as long as asked.")
@click.option("--frames", type=click.IntRange(min=100), default=100_000, show_default=True,
              help="Frames each model tracks, the recording looped.")
@click.option("--every", type=click.IntRange(min=1), default=10_000, show_default=True,
              help="Print RSS and ms/frame every N frames.")
@arm_option
def soak(test_path, calib, model, frames, every, arm):
    """A long run: each model tracks --frames frames of a looped recording through the tracking
    loop (CSV written, filtered online), with its memory and time per frame every --every
    frames; then the growth after warm-up and the drift of the time per frame."""
    from o3dtrack.experiments.bench import one_thread, soak_table
    from o3dtrack.io.recording import Recording

    one_thread()
    trackers = _trackers(model, calib, arm)
    click.echo(soak_table(Recording(test_path), trackers, frames=frames, every=every,
                          log=info))


@command.command("monitor")
@click.option("--test", "test_paths", required=True, multiple=True, type=click.Path(path_type=Path),
              help="A test recording with its robot log (the truth of where the arm is); repeat "
                   "with each camera's recording of the run to monitor them fused.")
@calib_option(multiple=True, help="Calibration of each --test recording, in order.")
@model_option(multiple=True, help="A model directory; repeat to compare models. With several "
                                  "--test, a model for fused clouds (train graph or train cnn "
                                  "--fused with every camera's --train).")
@click.option("--faults", type=click.IntRange(min=1), default=12, show_default=True,
              help="Faults of each kind injected (lost steps, collisions, occlusions).")
@thresholds_option
@nats_option
@click.option("--factor", type=click.FloatRange(min=0, min_open=True),
              help="With --thresholds error or tail: the thresholds as this multiple of the "
                   "measure [default: as `monitor --factor`].")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seeds where and when the faults are injected.")
@arm_option
def monitor(test_paths, calib, model, faults, thresholds, nats, factor, seed, arm):
    """The safety monitor on a recorded run: false alarms on the run as it is, and faults
    injected into it (lost steps of 3 and 6 degrees in each joint, collisions that stop the arm
    in the images while the log moves on, the log frozen as the arm moves off, a drift of 1
    degree per second, a hand over the arm), with the time to each alarm. `bench alarms`
    measures the same over an hour of simulated runs.
    Several --test recordings of one run are tracked fused, as `monitor SOURCE...` does; the
    hand then stands in front of the first camera only."""
    from o3dtrack.cli.options import check_pairs
    from o3dtrack.cli.track import load_tracker
    from o3dtrack.experiments.faults import FAULT_DEG, FAULT_MM, bench_monitor
    from o3dtrack.io.recording import Recording
    from o3dtrack.report.tables import text_table
    from o3dtrack.tracking.monitor import alarm_rule

    check_pairs(test_paths, calib, "--test recording")
    recordings = [Recording(p) for p in test_paths]
    rows = []
    for path in model:
        fitted, tracker = load_tracker(path, calib, arm, "native", "none")
        limits = alarm_rule(fitted, arm, measure=thresholds, factor=factor, nats=nats)
        info(f"{path.name}: {limits.describe()}")
        result = bench_monitor(recordings, tracker, fitted.smoother_, limits,
                               faults=faults, seed=seed,
                               log=info)
        rows.extend(monitor_rows(path.name, result, limits))
    click.echo(f"Monitor on {' + '.join(str(p) for p in test_paths)} (faults of {FAULT_DEG:g} deg "
               f"or {FAULT_MM:g} mm and more are due to be alarmed within 0.5 s)\n")
    click.echo(text_table(["model", "case", "cases", "alarmed", "in 0.5 s",
                           "delay median / worst s", "note"], rows))


def monitor_rows(name, result, thresholds):
    """The table rows of one model's ``bench_monitor`` result."""
    rule = (f"held {thresholds.confirm_s:g} s {result['held_deg']:.2f} / "
            f"{result['held_mm']:.1f} (thresholds {thresholds.deg:.2f} / {thresholds.mm:.1f})"
            if hasattr(thresholds, "deg") else f"sequential test at {thresholds.nats:g} nats")
    rows = [[name, "normal run", result["frames"], result["false_alarms"], "-", "-",
             f"largest divergence {result['max_deg']:.2f} deg / {result['max_mm']:.1f} mm, "
             f"{rule}; monitor {result['ms']:.3f} ms/frame"]]
    groups = {}
    for fault in result["faults"]:
        key = fault.kind + ("" if fault.offset_deg is None else f" {abs(fault.offset_deg):.0f} deg")
        groups.setdefault(key, []).append(fault)
    for key, group in groups.items():
        due = [f for f in group if f.due is not None]
        delays = [f.delay for f in due if f.delay is not None]
        quick = sum(d <= 0.5 for d in delays)
        rows.append([name, key, len(due), len(delays), quick,
                     f"{np.median(delays):.2f} / {max(delays):.2f}" if delays else "-",
                     f"{len(group) - len(due)} never reached the size" if len(due) < len(group)
                     else ""])
    occ = result["occlusions"]
    rows.append([name, "hand over the arm, 1 s", len(occ), sum(o["alarms"] > 0 for o in occ), "-",
                 "-", f"{sum(o['blind'] > 0 for o in occ)} went blind (no fault: an alarm is "
                      "false)"])
    return rows


@command.command("fusion")
@click.option("--test", "test_paths", required=True, multiple=True,
              type=click.Path(path_type=Path),
              help="Each camera's recording of the same test run, with the robot log.")
@calib_option(multiple=True)
@model_option(multiple=True, help="Each camera's own model, in the order of --test.")
@click.option("--fused", "fused_path", required=True, type=click.Path(file_okay=False,
                                                                      path_type=Path),
              help="The model for the fused clouds (train graph with every camera's --train).")
@arm_option
def fusion(test_paths, calib, model, fused_path, arm):
    """Fused cameras against each camera alone, on one test run: Table 3's errors (offline
    smoothed), the frames where the arm points at each camera, and ms per frame."""
    from o3dtrack.cli.options import check_pairs
    from o3dtrack.experiments.bench import bench_fusion
    from o3dtrack.io.recording import Recording
    from o3dtrack.report.tables import text_table
    from o3dtrack.tracking.models import load_model

    check_pairs(test_paths, calib, "--test recording")
    check_pairs(test_paths, model, "--test recording")
    runs = bench_fusion([Recording(p) for p in test_paths], calib,
                        [load_model(m, arm) for m in model], load_model(fused_path, arm), arm,
                        log=info)
    names = list(runs[0]["pointing"])
    header = ["cameras", "err_alpha deg", "err_pos mm"] + [f"pointing at {n}" for n in names] + \
        ["ms/frame"]
    rows = [[r["cameras"], f"{r['errors']['err_alpha_deg']:.2f}", f"{r['errors']['err_pos_mm']:.1f}"]
            + [_pointing(r["pointing"][n]) for n in names] + [f"{r['ms']:.1f}"] for r in runs]
    best = min(runs[:-1], key=lambda r: r["errors"]["err_alpha_deg"])
    fused = runs[-1]["errors"]
    click.echo(f"Fusion on {', '.join(str(p) for p in test_paths)} (Kalman smoothed; ms per "
               "frame include reading)\n")
    click.echo(text_table(header, rows))
    click.echo(f"\nfused / better single camera ({best['cameras']}): err_alpha "
               f"{fused['err_alpha_deg'] / best['errors']['err_alpha_deg']:.2f}, err_pos "
               f"{fused['err_pos_mm'] / best['errors']['err_pos_mm']:.2f} (target 0.8)")


def _pointing(errors):
    if not errors["frames"]:
        return "- (0 frames)"
    return (f"{errors['err_alpha_deg']:.2f} deg, {errors['err_pos_mm']:.1f} mm "
            f"({errors['frames']} frames)")


@command.command("generalise")
@output_option(folder=True, positional=True,
               help="Folder for each pair's runs, calibrations and models, and the results.")
@click.option("--pairs", type=click.IntRange(min=1), default=5, show_default=True,
              help="How many of the (arm variant, rig) pairs to run (5 held out, 8 for tuning).")
@click.option("--grid-frames", type=click.IntRange(min=100), default=1500, show_default=True,
              help="Frames of each training run (the whole grid, played faster).")
@click.option("--test-frames", type=click.IntRange(min=50), default=400, show_default=True,
              help="Frames of each squares test run (its start).")
@click.option("--cnn-pairs", type=click.IntRange(min=0), default=2, show_default=True,
              help="Train and score the CNNs (both cameras', and fused) on the first N pairs.")
@click.option("--cnn-minutes", type=click.FloatRange(min=0, min_open=True), default=12.0,
              show_default=True,
              help="The most training time of each CNN (its 30 epochs are cut to what fits).")
@click.option("--skip", type=click.IntRange(min=0), default=0, show_default=True,
              help="Leave out the first N pairs (to finish a run that stopped).")
@click.option("--calibration-only", is_flag=True,
              help="Only simulate the hold and training runs and calibrate (minutes a pair).")
@click.option("--tuning", "which", flag_value="tuning",
              help="Run the pairs the methods were tuned on instead of the held-out ones.")
@click.option("--reference", "which", flag_value="reference",
              help="Run our own default arm and rig instead, on the same shortened runs.")
@arm_option
def generalise(output, pairs, grid_frames, test_frames, cnn_pairs, cnn_minutes, calibration_only,
               skip, which, arm):
    """The whole chain on arms and rigs the trackers were not built on.

    For each pair (a detailed or random arm variant, a random or the default rig; seeds kept
    out of all tuning): simulate the hold, grid and squares runs into OUTPUT/<pair>, calibrate both
    cameras with --background and --refine, train a graph model per camera and one on both
    cameras' clouds fused (and, on the first --cnn-pairs pairs, a CNN on both cameras' clouds
    and one on their clouds fused), track the test run and score it. Prints one row per pair and the
    means. With the defaults it takes about an hour on two cores. With --arm a URDF, that arm
    (its own meshes) stands on each pair's rig, and its meshes are fitted as they are too.
    """
    from o3dtrack.errors import O3dTrackError
    from o3dtrack.experiments.generalise import (
        HELD_OUT,
        REFERENCE,
        TUNING,
        PairResult,
        Plan,
        pair_name,
        run_pair,
        tables,
        urdf_pairs,
    )
    from o3dtrack.report.results import RESULTS, write_results

    plan = Plan(grid_frames=grid_frames, test_frames=test_frames, cnn_pairs=cnn_pairs,
                cnn_minutes=cnn_minutes, calibration_only=calibration_only)
    which = which or "held-out"
    chosen = {"tuning": TUNING, "reference": REFERENCE, "held-out": HELD_OUT}[which]
    if arm.meshes is not None:  # the user's own arm on the pairs' rigs
        chosen = urdf_pairs(chosen)
    chosen = chosen[:pairs]
    results = []
    for k, pair in enumerate(chosen):
        if k < skip:
            continue
        info(f"pair {k + 1}/{len(chosen)}: {pair_name(pair)}")
        folder = output / "-".join(str(p) for p in pair)
        try:
            results.append(run_pair(folder, pair, arm, plan, cnn=k < cnn_pairs,
                                    log=info))
        except O3dTrackError as exc:  # one pair's failure is its row, not the end of the run
            click.echo(f"   failed: {exc}", err=True)
            results.append(PairResult(pair, failed=str(exc)))
            continue
        info(f"   {results[-1].seconds / 60:.1f} min")
    pairs = len(results)
    runs = "calibration only" if calibration_only else (
        f"test {test_frames} frames, CNN on {max(min(cnn_pairs, len(chosen)) - skip, 0)} pairs "
        f"({cnn_minutes:g} min each)")
    arm_line = f"arm {arm.name} (URDF), " if arm.meshes is not None else ""
    description = (f"{arm_line}{pairs} {which} pairs, grid {grid_frames} frames, {runs}")
    summary, headline = tables(results, which, description)
    click.echo(f"\n{summary.title}; calibration against the true camera pose, tracking "
               "Kalman-smoothed (offline), both cameras averaged\n")
    click.echo(summary.text())
    write_results(output, "generalise", [summary, headline], which=which)
    info(f"\n{output / RESULTS}: the tables, for `o3dtrack bench report`")


@command.command("alarms")
@output_option(folder=True, positional=True,
               help="Folder for the simulated rig, its models and runs (kept for a rerun), and "
                    "the results.")
@click.option("--minutes", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Held-out clean motion to run, minutes [default: all of it, 61 min].")
@click.option("--no-tuning", "tuning", flag_value=False, default=True,
              help="Leave out the tuning runs the default sensitivity is chosen on.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Runs tracked side by side, one process each [default: the cores].")
@click.option("--pair", default=None, metavar="VARIANT:SEED:RIG:SEED",
              help="Another arm and rig, as `bench generalise` names its pairs (e.g. "
                   "detailed:0:random:201) [default: our default arm on the default rig].")
def alarms(output, minutes, tuning, workers, pair):
    """The safety monitor's false alarms per hour and detection delays, one camera and two
    fused, over an hour of clean simulated motion of our default arm and rig.

    Simulates the rig into OUTPUT (hold, grid training run, calibration, a graph model of the left
    camera and one of both fused; kept where they are there already), then the clean runs
    (moves between random poses and the squares, at several speeds and seeds), tracks each once
    and runs the monitor over them at each sensitivity of its sequential test and with fixed
    thresholds: every alarm on a clean run is false, and faults put into the runs (steps of 2,
    3 and 6 degrees in a joint, the log frozen, the arm stopped, a drift of 1 degree per second)
    give the delays. Writes OUTPUT/results.json (for `bench report`) and OUTPUT/plots/alarms.png,
    the false alarms against the delays. About 45 minutes on two cores.
    """
    from o3dtrack.arm.loader import load_arm
    from o3dtrack.errors import O3dTrackError
    from o3dtrack.experiments.alarms import bench_alarms, plot_curve
    from o3dtrack.report.results import RESULTS, write_results

    scene = None
    if pair is not None:
        parts = pair.split(":")
        if len(parts) != 4 or parts[0] not in ("default", "detailed", "random") or \
                parts[2] not in ("default", "random") or not all(p.isdigit() for p in parts[1::2]):
            raise click.BadParameter(f"expected VARIANT:SEED:RIG:SEED such as "
                                     f"detailed:0:random:201, got {pair!r}", param_hint="--pair")
        scene = {"arm_variant": parts[0], "variant_seed": int(parts[1]), "rig": parts[2],
                 "rig_seed": int(parts[3])}
    with StepBars("bench alarms") as progress:
        tables, figure, chosen = bench_alarms(output, load_arm(), minutes=minutes, tuning=tuning,
                                              workers=workers, scene=scene, progress=progress,
                                              log=info)
    for table in tables:
        click.echo(f"\n{table.title}\n")
        click.echo(table.text())
        click.echo(f"\n{table.note}")
    try:
        info(f"{plot_curve(figure, prepare_output(output / 'plots' / 'alarms.png'))}")
    except O3dTrackError as exc:  # no matplotlib: the tables hold it all
        click.echo(f"no plot: {exc}", err=True)
    write_results(output, "alarms", tables, chosen_nats=chosen, figure=figure, pair=pair)
    info(f"\n{output / RESULTS}: the tables, for `o3dtrack bench report`")


@command.command("report")
@click.argument("folders", metavar="DIR...", nargs=-1, required=True,
                type=click.Path(file_okay=False, path_type=Path))
@output_option(folder=True, default=Path("docs/results"),
               help="Folder of the results pages to write.")
@click.option("--readme", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Also put the headline table between this README's results markers.")
def report(folders, output, readme):
    """Write the results pages from what `demo`, `bench generalise` and `bench alarms` measured.

    Each DIR is the output folder of `o3dtrack demo`, `o3dtrack bench generalise` or `o3dtrack
    bench alarms`, with its results.json. The pages (accuracy, calibration, held-out arms and
    rigs, speed, the safety monitor, and an index
    with the headline table) start with the command that measured them, its commit, date and
    machine; a page whose run is not among the DIRs is left as it is.
    """
    from o3dtrack.report.results import HEADLINE_START, read_results, update_readme, write_pages

    sources = [read_results(folder) for folder in folders]
    for path in write_pages(sources, output):
        click.echo(f"{path}")
    if readme is not None and not update_readme(readme, sources):
        raise click.ClickException(f"{readme}: no headline markers ({HEADLINE_START} ...) to "
                                   "write the table between")
