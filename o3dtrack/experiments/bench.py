"""Benchmarks behind ``o3dtrack bench``: they measure, and return printable tables."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from o3dtrack.arm.model import azimuth_deg
from o3dtrack.estimators.cnn.voxels import rotate_about_z
from o3dtrack.estimators.correction import CORRECTIONS
from o3dtrack.estimators.graphfit import GraphFitter, fit_run
from o3dtrack.estimators.paper import PaperGraphFitter, paper_run
from o3dtrack.io.png import decode_depth_png
from o3dtrack.io.recording import evenly_spaced
from o3dtrack.io.sources import LIVE_QUEUE, BadFrame, FolderSource, LoopSource, PacedSource
from o3dtrack.report.metrics import run_errors
from o3dtrack.report.tables import Table, text_table
from o3dtrack.tracking.chain import track_recordings
from o3dtrack.tracking.loop import track_source
from o3dtrack.tracking.models import GraphModel
from o3dtrack.tracking.trackers import GraphTracker
from o3dtrack.vision.background import ArmMask, mask_iou
from o3dtrack.vision.camera import Camera
from o3dtrack.vision.cloud import arm_cloud


def one_thread():
    """Benchmarks time one thread, as the paper did: BLAS, OpenCV and torch pools set to one."""
    import cv2
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def learnable_pixels(train, samples=300, covered=0.8):
    """Pixels the training run showed free of the arm at least 1 - ``covered`` of the time."""
    if train.mask_files is None:
        return None
    index = evenly_spaced(len(train), samples)
    share = np.mean([train.frame(i).mask == 255 for i in index], axis=0)
    return share < covered


def mask_scores(model, frames, learnable):
    """A fitted subtractor on frames with ground-truth masks.

    Returns
    -------
    masks : list of ndarray
    scores : dict
        ``iou`` and ``iou_min`` (mean and worst arm-mask IoU), ``iou_learnable`` (on the pixels of
        ``learnable`` only; NaN without it) and ``ms`` (median per frame).
    """
    ious, known, ms, masks = [], [], [], []
    for frame in frames:
        t0 = time.perf_counter()
        mask = model.predict(frame)
        ms.append(1000 * (time.perf_counter() - t0))
        truth = frame.mask == 255
        ious.append(mask_iou(mask, truth))
        if learnable is not None:
            known.append(mask_iou(mask & learnable, truth & learnable))
        masks.append(mask)
    return masks, {"iou": float(np.mean(ious)), "iou_min": float(np.min(ious)),
                   "iou_learnable": float(np.mean(known)) if known else float("nan"),
                   "ms": float(np.median(ms))}


def background_table(models, train, test, *, every=3, zone=None, reach=None):
    """Fit each subtractor on ``train``, score it on ``test``'s ground-truth masks.

    With ``zone`` and ``reach`` (an o3dtrack.vision.background.ArmZone and ArmReach of the test
    camera), each subtractor is also scored as the trackers use it: completed with the zone and
    the depth within reach before a background without depth, holes filled (ArmMask).

    Returns
    -------
    str
        One row per model: fit seconds, mean and worst arm-mask IoU, median ms per frame; then
        the point cloud made from the first model's mask (completed, with ``zone``): ms per
        frame, points per frame.
    """

    rows, first = [], None
    frames = [test.frame(i) for i in range(0, len(test), every)]
    learnable = learnable_pixels(train)

    def row(name, model, fit_s):
        masks, score = mask_scores(model, frames, learnable)
        rows.append([name, fit_s, f"{score['iou']:.3f}", f"{score['iou_min']:.3f}",
                     "-" if learnable is None else f"{score['iou_learnable']:.3f}",
                     f"{score['ms']:.2f}"])
        return masks

    for name, model in models.items():
        t0 = time.perf_counter()
        model.fit(train)
        masks = row(name, model, f"{time.perf_counter() - t0:.1f}")
        if zone is not None:
            masks = row(f"{name} + arm zone and reach, holes filled",
                        ArmMask(model, zone, reach=reach), "-")
        first = masks if first is None else first
    table = text_table(["subtractor", "fit s", "IoU mean", "IoU min", "IoU learnable", "ms/frame"], rows)
    ms, counts = [], []
    for frame, mask in zip(frames, first):
        t0 = time.perf_counter()
        points = arm_cloud(frame, mask)
        ms.append(1000 * (time.perf_counter() - t0))
        counts.append(len(points))
    note = ("\nIoU learnable: only pixels that the training run showed free of the arm at least a "
            "fifth of the time\n(from its masks/); no per-pixel subtractor can know the others."
            if learnable is not None else "")
    return (f"{table}{note}\n\nscored on {len(frames)} frames of {test.path}\n"
            f"point cloud from the first mask: {np.median(ms):.2f} ms/frame, "
            f"{int(np.median(counts))} points/frame (median)")


def _mae_deg(angles, truth):
    use = np.isfinite(angles).all(axis=1) & np.isfinite(truth).all(axis=1)
    return np.degrees(np.abs(angles[use] - truth[use]).mean(axis=0)), int((~use).sum())


def graph_sweep_table(arm, clouds, truth, *, n_kmeans=(20, 40, 60), n_graph=(3, 4, 5, 6)):
    """The paper's Table 2: k-means centres x graph points, ms per frame and raw per-angle MAE.

    Parameters
    ----------
    clouds : list of ndarray (n_i, 3), robot frame, consecutive frames of a test run
    truth : ndarray, shape (n, 3), radians
    """

    rows = []
    for k in n_kmeans:
        for g in n_graph:
            fits = fit_run(GraphFitter(arm, n_kmeans=k, n_graph=g), clouds)
            angles, seconds = fits.angles, fits.seconds
            mae, missed = _mae_deg(angles, truth)
            timed = seconds[seconds > 0] * 1000
            rows.append([str(k), str(g), f"{timed.mean():.2f}", f"{np.median(timed):.2f}",
                         *(f"{m:.2f}" for m in mae), f"{mae.mean():.2f}"])
    return text_table(["N_kmeans", "N_graph", "ms mean", "ms median", "MAE B", "MAE L", "MAE R",
                       "mean"], rows)


def correction_table(arm, train, test, *, config=None, kinds=("huber", "sgd", "mlp")):
    """The paper's Fig. 7 as a table: each correction regressor's test errors.

    ``train`` and ``test`` are (clouds, truth) pairs; the graph is fitted once on each, then every
    regressor learns on the training fits and corrects the test fits.
    """

    fits = {}
    for name, (clouds, truth) in (("train", train), ("test", test)):
        fits[name] = fit_run(GraphFitter(arm, **(config or {})), clouds).angles, truth
    (raw_train, y_train), (raw_test, y_test) = fits["train"], fits["test"]
    use_train = np.isfinite(raw_train).all(axis=1) & np.isfinite(y_train).all(axis=1)
    use_test = np.isfinite(raw_test).all(axis=1) & np.isfinite(y_test).all(axis=1)

    def row(name, predicted, fit_s, ms):
        mae = np.degrees(np.abs(predicted - y_test[use_test]).mean(axis=0))
        pos = np.linalg.norm(arm.tool_from_angles(predicted)
                             - arm.tool_from_angles(y_test[use_test]), axis=1).mean() * 1000
        return [name, fit_s, ms, *(f"{m:.2f}" for m in mae), f"{mae.mean():.2f}", f"{pos:.1f}"]

    rows = [row("none (raw fit)", raw_test[use_test], "-", "-")]
    for kind in kinds:
        t0 = time.perf_counter()
        model = CORRECTIONS[kind]().fit(raw_train[use_train], y_train[use_train])
        fit_s = time.perf_counter() - t0
        x = raw_test[use_test]
        t0 = time.perf_counter()
        for i in range(min(len(x), 200)):  # one frame at a time, as the tracker calls it
            model.predict(x[i:i + 1])
        ms = 1000 * (time.perf_counter() - t0) / min(len(x), 200)
        rows.append(row(kind, model.predict(x), f"{fit_s:.1f}", f"{ms:.3f}"))
    return text_table(["correction", "fit s", "ms/frame", "MAE B", "MAE L", "MAE R", "err_alpha",
                       "err_pos mm"], rows) + (f"\n\ntrained on {use_train.sum()} frames, tested on "
                                               f"{use_test.sum()} frames")


def baseline_table(arm, train, test, viewpoint, *, progress=None):
    """o3dtrack's graph tracker against the paper's own method (``o3dtrack.estimators.paper``), trained
    and tested on the same clouds, one thread.

    Parameters
    ----------
    train, test : (clouds, truth)
        Consecutive frames of the training and the test run, robot frame, radians.
    viewpoint : ndarray, shape (3,)
        The camera's position (o3dtrack learns the arm's surface from the side it saw).
    progress : callable(label, done, total) or None

    Returns
    -------
    str
        Per method: ms per frame of k-means and of the fit, the raw and the corrected per-angle
        MAE and the tool's error on the test run; then the speed-up and the error ratio.
    """

    def step(label, total):
        return None if progress is None else (lambda done: progress(label, done, total))

    (train_clouds, train_truth), (test_clouds, test_truth) = train, test
    scores = {}
    model = GraphModel(arm).fit(train_clouds, train_truth, viewpoint=viewpoint,
                                progress=step("o3dtrack: training run", len(train_clouds)))
    raw, ms = _timed_run(model.fitter(), test_clouds)
    scores["o3dtrack (learned shape)"] = raw, model.correction_, ms

    paper = PaperGraphFitter(arm)
    fits, _ = paper_run(paper, train_clouds, progress=step("paper: training run", len(train_clouds)))
    use = np.isfinite(fits).all(axis=1) & np.isfinite(train_truth).all(axis=1)
    correction = CORRECTIONS["huber"]().fit(fits[use], train_truth[use])
    raw, seconds = paper_run(paper, test_clouds, progress=step("paper: test run", len(test_clouds)))
    timed = seconds[seconds.sum(axis=1) > 0] * 1000
    scores["paper (KMeans 40, free nodes, Powell)"] = raw, correction, timed.mean(axis=0)

    rows, totals, errors = [], {}, {}
    for name, (raw, correct, ms) in scores.items():
        use = np.isfinite(raw).all(axis=1) & np.isfinite(test_truth).all(axis=1)
        corrected = correct.predict(raw[use])
        mae_raw = np.degrees(np.abs(raw[use] - test_truth[use]).mean(axis=0))
        mae = np.degrees(np.abs(corrected - test_truth[use]).mean(axis=0))
        tool = 1000 * np.linalg.norm(arm.tool_from_angles(corrected)
                                     - arm.tool_from_angles(test_truth[use]), axis=1).mean()
        totals[name], errors[name] = ms.sum(), (mae.mean(), tool)
        rows.append([name, f"{ms[0]:.2f}", f"{ms[1]:.2f}", f"{ms.sum():.2f}",
                     f"{mae_raw.mean():.2f}", *(f"{m:.2f}" for m in mae), f"{mae.mean():.2f}",
                     f"{tool:.1f}"])
    ours, theirs = list(scores)
    table = text_table(["graph method", "k-means ms", "fit ms", "ms/frame", "raw MAE",
                        "MAE B", "MAE L", "MAE R", "MAE mean", "tool mm"], rows)
    return (f"{table}\n\nspeed-up {totals[theirs] / totals[ours]:.1f}x; corrected error "
            f"{errors[ours][0] / errors[theirs][0]:.2f} of the paper's in angle, "
            f"{errors[ours][1] / errors[theirs][1]:.2f} in tool position\n"
            f"trained on {len(train_clouds)} frames, tested on {len(test_clouds)} frames; "
            "MAE in degrees, corrected unless marked raw")


def _timed_run(fitter, clouds):
    """The raw fits (n, 3) of consecutive clouds as the tracker runs them, and the mean ms per
    frame of k-means and of the fit (2,)."""
    fitter.reset()
    angles, ms = np.full((len(clouds), 3), np.nan), []
    for i, points in enumerate(clouds):
        t0 = time.perf_counter()
        kept = fitter.link_points(points)
        if len(kept) < 2 * fitter.n_kmeans:
            fitter.reset()
            continue
        centres = fitter.reduce(kept)
        t1 = time.perf_counter()
        angles[i] = fitter.fit_centres(centres, kept).angles
        ms.append((t1 - t0, time.perf_counter() - t1))
    return angles, 1000 * np.mean(ms, axis=0)


def stage_table(recording, trackers, *, frames=200):
    """The paper's Table 4: mean ms per frame of each stage, one thread, for each model, as a
    :class:`~o3dtrack.report.tables.Table`.

    Parameters
    ----------
    recording : o3dtrack.io.recording.Recording
    trackers : dict of str to tracker
        GraphTracker or CnnTracker objects of one camera; each model's Kalman smoother, if it
        has one, times the online filter.
    frames : int
        Consecutive frames timed (from the start of the recording).
    """

    n = min(frames, len(recording))
    stages = ["frame read", "background", "point cloud", "k-means", "graph fit", "correction",
              "CNN", "Kalman (online)"]
    columns, beside, decode = {}, {}, {}
    for name, tracker in trackers.items():
        times = {s: [] for s in stages}
        smoother = tracker.model.smoother_
        online = smoother.online() if smoother is not None else None
        camera = tracker.camera
        # untimed: lazy imports and compiled code load once
        tracker.track(recording.frame(0, mask=False, color=False))
        tracker.reset()

        def timed(stage, fn, *args, times=times, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            times[stage].append(1000 * (time.perf_counter() - t0))
            return out

        depth_ms = []
        for i in range(n):
            depth_ms.append(_depth_decode_ms(recording.depth_files[i]))
            frame = timed("frame read", recording.frame, i, mask=False, color=False)
            mask = timed("background", camera.mask.predict, frame)
            points = timed("point cloud", arm_cloud, frame, mask, camera.cam2robot)
            result = None
            if isinstance(tracker, GraphTracker):
                fitter = tracker.fitter

                def reduce(points, fitter=fitter):
                    kept = fitter.link_points(points)
                    return (fitter.reduce(kept) if len(kept) >= 2 * fitter.n_kmeans else None), kept

                centres, kept = timed("k-means", reduce, points)
                if centres is not None:
                    fit = timed("graph fit", fitter.fit_centres, centres, kept)
                    result = timed("correction", tracker.correct, fit)
            else:
                result = timed("CNN", tracker.estimate, points)
            if online is not None and result is not None and result.status == "ok":
                timed("Kalman (online)", online.update, result.angles, frame.timestamp,
                      result.residual)
        columns[name] = {s: (np.mean(v) if v else None) for s, v in times.items()}
        decode[name] = np.mean(depth_ms)
        beside[name] = _with_reader(recording, tracker, smoother, n)
    names = list(trackers)
    rows = [[s, *(f"{columns[m][s]:.2f}" if columns[m][s] is not None else "-" for m in names)]
            for s in stages]
    rows.insert(1, ["depth PNG decode (part of frame read)", *(f"{decode[m]:.2f}" for m in names)])
    totals = {m: sum(v for v in columns[m].values() if v is not None) for m in names}
    rows.append(["total", *(f"{totals[m]:.2f}" for m in names)])
    rows.append(["FPS", *(f"{1000 / totals[m]:.1f}" for m in names)])
    rows.append(["with a reader thread: ms per frame", *(f"{beside[m]:.2f}" for m in names)])
    rows.append(["with a reader thread: FPS", *(f"{1000 / beside[m]:.1f}" for m in names)])
    return Table("table4", "Table 4: ms per frame, one thread",
                 ["stage (ms per frame, one thread)", *names], rows,
                 f"{n} frames of {recording.path}; the depth PNG's decode is timed again apart "
                 "from the frame read (the file already in memory) and counts once, in the "
                 "frame read; with a reader thread: the same frames read ahead on a second "
                 "thread (`track` on a recording), wall-clock time of the whole loop")


def _depth_decode_ms(path):
    """Milliseconds to decode one depth PNG as a recording does, the file's bytes read first."""
    data = path.read_bytes()
    t0 = time.perf_counter()
    if decode_depth_png(data) is None:
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return 1000 * (time.perf_counter() - t0)


def _with_reader(recording, tracker, smoother, n):
    """Wall-clock ms per frame of tracking ``n`` frames as ``track`` reads a recording: the
    frames decoded ahead on a reader thread, the estimate and the online filter on this one."""

    online = smoother.online() if smoother is not None else None
    tracker.reset()
    count, t0 = 0, time.perf_counter()
    for frame in FolderSource(recording.path):
        if count == n:
            break
        count += 1
        if isinstance(frame, BadFrame):
            continue
        _, result = tracker.track(frame)
        if online is not None and result.status == "ok":
            online.update(result.angles, frame.timestamp, result.residual)
    return 1000 * (time.perf_counter() - t0) / max(count, 1)


def live_table(recording, trackers, *, fps=90.0, seconds=60.0, frames=150, core=None,
               queues=None):
    """Each tracker fed frames at a live camera's pace (``PacedSource``), on one core, through
    a camera's frame queue of each size in ``queues``.

    Parameters
    ----------
    recording : o3dtrack.io.recording.Recording
        Its first ``frames`` frames are decoded up front (colour included, as a camera delivers
        them) and played forward and backward.
    trackers : dict of str to tracker
    fps, seconds : float
    core : int or None
        The CPU to pin this process to (Linux): one core for the camera's clock, the tracker and
        all; None keeps the current affinity.
    queues : sequence of int, optional
        The frame queues to run each tracker through (default: 1, the SDK pipeline's own, and
        ``LIVE_QUEUE``, the live sources').

    Returns
    -------
    str
        Per tracker: frames offered, tracked, dropped (and of those, dropped in host stalls), the
        time from a frame's arrival to the tracker being ready for the next (median, 99th
        percentile, worst), and the clock thread's own worst lateness.
    """
    import os
    import tempfile
    from pathlib import Path

    queues = sorted(set(queues or (1, LIVE_QUEUE)))
    if core is not None:
        os.sched_setaffinity(0, {core})
    decoded = [recording.frame(i, mask=False) for i in range(min(frames, len(recording)))]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, tracker in trackers.items():
            tracker.track(decoded[0])  # untimed: lazy imports and compiled code load once
            for queue in queues:
                source = PacedSource(decoded, fps, seconds, queue=queue)
                run = track_source(source, tracker, Path(tmp) / "track.csv",
                                   smoother=tracker.model.smoother_, smooth="online")
                busy = 1000 * np.array(source.busy_s)
                rows.append([name, str(queue), str(source.offered), str(len(run.frames)),
                             str(source.dropped), str(source.dropped_late),
                             f"{np.median(busy):.2f}", f"{np.percentile(busy, 99):.2f}",
                             f"{busy.max():.2f}", f"{1000 * source.clock_late_s:.1f}"])
    where = f"core {core}" if core is not None else f"{len(os.sched_getaffinity(0))} cores"
    return (text_table(["model", "queue", "offered", "tracked", "dropped", "in host stalls",
                        "ms median", "ms p99", "ms worst", "clock late, ms"], rows)
            + f"\n\n{fps:g} FPS for {seconds:g} s on {where}: the first {len(decoded)} frames of "
              f"{recording.path} ({decoded[0].depth.shape[1]}x{decoded[0].depth.shape[0]}), "
              "forward and back;\nqueue: the frames the camera holds while the tracker is busy "
              "(a full queue drops its oldest);\nms: from a frame's arrival to the tracker "
              f"ready for the next, its wait in the queue included (the camera's interval is "
              f"{1000 / fps:.1f} ms);\nin host stalls: frames dropped "
              "while the clock thread itself woke more than an interval late (the host stalled "
              "every thread)")


def rss_mb():
    """This process's resident memory, MB (Linux /proc), or NaN where it cannot be read."""
    import os

    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError, IndexError):
        return float("nan")


def soak_table(recording, trackers, *, frames=100_000, every=10_000, window=1000, log=None):
    """Each tracker through ``track`` for ``frames`` frames of a recording looped
    (``LoopSource``), filtered online, its CSV written as a live run's is.

    Parameters
    ----------
    recording : o3dtrack.io.recording.Recording
        Its first 150 frames are decoded up front and played forward and back.
    trackers : dict of str to tracker
    every : int
        A line of RSS and ms/frame every this many frames (to ``log`` as it comes).
    window : int
        The frames whose time is compared, first against last.

    Returns
    -------
    str
        Per tracker: RSS after the first block (warm-up) and at the end, its growth, and
        ms/frame over the first and the last ``window`` frames, their ratio.
    """
    import tempfile
    from pathlib import Path

    log = log or (lambda line: None)
    decoded = [recording.frame(i, mask=False, color=False) for i in range(min(150, len(recording)))]
    window = max(1, min(window, frames // 2))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, tracker in trackers.items():
            stamps, blocks = np.zeros(frames + 1), []
            start = [time.perf_counter()]

            def progress(done, _rate, stamps=stamps, blocks=blocks, name=name, start=start):
                stamps[done] = time.perf_counter() - start[0]
                if done % every == 0 or done == frames:
                    last = blocks[-1][0] if blocks else 0
                    ms = 1000 * (stamps[done] - stamps[last]) / max(done - last, 1)
                    blocks.append((done, rss_mb(), ms))
                    log(f"{name}: {done} frames, RSS {blocks[-1][1]:.0f} MB, {ms:.2f} ms/frame")

            start[0] = time.perf_counter()
            track_source(LoopSource(decoded, frames), tracker, Path(tmp) / "soak.csv",
                         smoother=tracker.model.smoother_, smooth="online", progress=progress,
                         keep=False)
            first = 1000 * stamps[window] / window
            last = 1000 * (stamps[frames] - stamps[frames - window]) / window
            warm = blocks[0][1]
            rows.append([name, str(frames), f"{warm:.0f}", f"{blocks[-1][1]:.0f}",
                         f"{blocks[-1][1] - warm:+.0f}", f"{first:.2f}", f"{last:.2f}",
                         f"{last / first:.2f}"])
    return (text_table(["model", "frames", "RSS MB after warm-up", "RSS MB at the end", "growth MB",
                        f"ms/frame first {window}", f"ms/frame last {window}", "last / first"], rows)
            + f"\n\nwarm-up: the first {min(every, frames)} frames; the frames are the first "
              f"{len(decoded)} of {recording.path}, forward and back; every frame tracked, "
              "filtered online and written, one thread")


def _dense_twin(net, grid_shape):
    """A dense torch.nn.Conv3d network of the same widths as ``net`` (an ArmNet), for a grid at
    its patch size: the same levels with dense layers, layer for layer (the patch conv becomes a
    3x3x3 conv on the coarse grid). Untrained: it is timed only."""
    import torch
    from torch import nn

    from o3dtrack.estimators.cnn.sparse import SparseConv3d, SparseMaxPool3d, SparseReLU, SubMConv3d

    layers = [nn.Conv3d(4, net.channels[0], 3, padding=1)]
    for layer in list(net.stages)[1:]:
        if isinstance(layer, SubMConv3d):
            layers.append(nn.Conv3d(layer.in_channels, layer.out_channels, 3, padding=1))
        elif isinstance(layer, SparseConv3d):
            layers.append(nn.Conv3d(layer.in_channels, layer.out_channels, 2, stride=2))
        elif isinstance(layer, SparseMaxPool3d):
            layers.append(nn.MaxPool3d(2, ceil_mode=True))
        elif isinstance(layer, SparseReLU):
            layers.append(nn.ReLU())
    layers = nn.Sequential(*layers)
    with torch.no_grad():
        cells = layers(torch.zeros((1, 4, *grid_shape))).numel()
    return nn.Sequential(layers, nn.Flatten(), nn.Linear(cells, 128), nn.ReLU(), nn.Linear(128, 3))


def cnn_table(net, coder, clouds, *, repeat=1):
    """The CNN's inference, one frame at a time: the native sparse layers on 1 mm voxels, the same
    widths as dense Conv3d on a grid at the network's patch size, and spconv if it is installed.

    Returns a printable table of ms per frame (voxelisation included) and voxels per frame.
    """
    import torch

    rows = []
    net.eval()
    with torch.no_grad():
        x, _ = coder.inputs([clouds[0]])
        net(x)  # warm-up
        ms, voxels = [], []
        for _ in range(repeat):
            for points in clouds:
                t0 = time.perf_counter()
                x, _ = coder.inputs([points])
                net(x)
                ms.append(1000 * (time.perf_counter() - t0))
                voxels.append(len(x.coords))
        rows.append(["sparse, native PyTorch layers", "1 mm", f"{np.mean(ms):.2f}",
                     f"{np.median(ms):.2f}", str(int(np.median(voxels)))])

        grid = coder.grid
        shape = tuple(int(-(-int(n) // net.patch)) for n in grid.size)
        dense = _dense_twin(net, shape).eval()
        ms = []
        for points in clouds[:max(3, len(clouds) // 10)]:
            t0 = time.perf_counter()
            heading = coder.inputs([points])[1][0]
            ijk = grid.voxels_from_cloud(rotate_about_z(points, np.pi / 2 - heading)) // net.patch
            cube = torch.zeros((1, 4, *shape))
            i, j, k = (torch.as_tensor(a) for a in ijk.T)
            cube[0, 0, i, j, k] = 1.0
            cube[0, 1:, i, j, k] = torch.as_tensor(ijk / (np.array(shape) / 2.0) - 1.0,
                                                   dtype=torch.float32).T
            dense(cube)
            ms.append(1000 * (time.perf_counter() - t0))
        rows.append(["dense torch Conv3d (untrained twin)", f"{net.patch} mm", f"{np.mean(ms):.2f}",
                     f"{np.median(ms):.2f}", f"{int(np.prod(shape))} cells"])
        try:
            from o3dtrack.estimators.cnn.spconv_backend import SpconvArmNet

            twin = SpconvArmNet(net).eval()
            x, _ = coder.inputs([clouds[0]])
            twin(x)
        except Exception as exc:  # not installed, or a build that cannot run here
            rows.append(["spconv", "1 mm", "-", "-", f"unavailable ({str(exc).splitlines()[0][:60]})"])
        else:
            ms, worst = [], 0.0
            for points in clouds:
                t0 = time.perf_counter()
                x, _ = coder.inputs([points])
                out = twin(x)
                ms.append(1000 * (time.perf_counter() - t0))
                worst = max(worst, float((out - net(x)).abs().max()))
            rows.append(["spconv (same weights)", "1 mm", f"{np.mean(ms):.2f}", f"{np.median(ms):.2f}",
                         f"outputs within {worst:.1e} of native"])
    return text_table(["layers", "grid", "ms mean", "ms median", "voxels"], rows) + (
        f"\n\n{len(clouds)} frames, one at a time, one thread")


def bench_fusion(recordings, calibs, single_models, fused_model, arm, *, pointing_deg=5.0,
                 log=None):
    """Each camera tracked alone with its model, and all of them fused with ``fused_model``,
    on the same run: Table 3's errors (offline smoothed), the same on the frames where the arm
    points at each camera (B within ``pointing_deg`` of its azimuth), and ms per frame.

    Returns
    -------
    list of dict
        One per run ('left', ..., then the fused one): ``cameras``, ``errors``, ``pointing``
        (per camera name: the errors on its frames), ``ms``.
    """
    log = log or (lambda line: None)
    cameras = [Camera.load(c, arm) for c in calibs]
    truth = np.radians(recordings[0].state_at()[0])
    pointing = {c.name: np.abs(np.degrees(truth[:, 0]) - azimuth_deg(c)) < pointing_deg
                for c in cameras}
    runs = [([rec], [camera], model)
            for rec, camera, model in zip(recordings, cameras, single_models)]
    runs.append((recordings, cameras, fused_model))
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for recs, cams, model in runs:
            name = "+".join(c.name for c in cams)
            log(f"tracking {name}")
            run = track_recordings(recs, model, cams, Path(tmp) / "t.csv")
            out.append({"cameras": name, "errors": run_errors(run, recordings[0], arm),
                        "pointing": {c: run_errors(run, recordings[0], arm, mask[:len(run.frames)])
                                     for c, mask in pointing.items()},
                        "ms": 1000 * run.seconds / max(len(run.frames), 1)})
    return out
