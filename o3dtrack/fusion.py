"""Several calibrated cameras as one observer: their frames matched in time and their arm clouds
merged in the robot frame, tracked as one cloud.

- :class:`MatchedSources` walks the first source's frames and, for each, takes from every other
  source its frame nearest in time within a tolerance (default: half the first source's frame
  interval). A source that ends or has no frame near a time leaves the others running.
- :func:`fuse_clouds` merges the clouds on a voxel grid at the coarsest camera's pixel spacing,
  so that what two cameras both see counts once and the cost stays flat. In each voxel the
  points are averaged with weights of one over each camera's depth variance there (a D435's
  noise grows as Z^2), so the nearer camera counts more.
- :class:`FusedTracker` tracks the merged cloud with one model. The graph fit learns which
  surface samples can be seen from the positions of the cameras that contributed. A fused graph
  model also holds one model per camera; each camera's own cloud is tracked with its own, and
  the estimates are combined with the fused one (:func:`combine_estimates`). The fits' errors
  differ from one another more than they agree: on two tuning pairs their correlation was 0.1-0.5.
  Each counts by its error near the pose (:func:`combine_at_pose`), learned from its training
  run (``o3dtrack.errormap``): a camera the arm points at sees it end-on and reads it poorly,
  and the fits of the cameras that see it side-on then count more.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from o3dtrack.io.sources import BadFrame
from o3dtrack.pipeline import TrackResult


@dataclass
class FusedItem:
    """One time step: the first source's frame index and time, and each source's frame (a
    Frame, a BadFrame, or None where it had none near the time)."""

    index: int
    timestamp: float
    frames: list

    @property
    def arrived(self):
        """When the first source's frame reached the host (a live camera's), or None."""
        return getattr(self.frames[0], "arrived", None) if self.frames else None


@dataclass
class MatchReport:
    """How the sources' frames were matched: per source after the first, the frames matched to
    a time step and those left over (no step near them)."""

    tolerance: float | None = None
    matched: list = field(default_factory=list)
    unmatched: list = field(default_factory=list)

    def describe(self, names):
        parts = [f"{name}: {m} frames matched, {u} unmatched"
                 for name, m, u in zip(names[1:], self.matched, self.unmatched)]
        tol = "" if self.tolerance is None else f" (within {1000 * self.tolerance:.0f} ms)"
        return f"frames matched to {names[0]}'s{tol}: " + "; ".join(parts)


class MatchedSources:
    """The sources' frames matched to the first source's frame times (see the module).

    Parameters
    ----------
    sources : list of o3dtrack.io.sources.Source
    tolerance : float, seconds, optional
        Default: half the first source's median frame interval, as measured from its first
        frames.
    """

    def __init__(self, sources, tolerance=None):
        self.sources = list(sources)
        self.tolerance = tolerance
        self.report = MatchReport(tolerance, [0] * (len(sources) - 1), [0] * (len(sources) - 1))
        self.live = self.sources[0].live
        self.length = self.sources[0].length
        self.name = "+".join(s.name for s in self.sources)

    @property
    def ended(self):
        reasons = dict.fromkeys(s.ended for s in self.sources if s.ended)  # each reason once
        return "; ".join(reasons) or None

    def __iter__(self):
        others = [iter(s) for s in self.sources[1:]]
        self._pending = [None] * len(others)   # the next frame of each other source, read ahead
        self._done = [False] * len(others)
        last, intervals = None, []
        for item in self.sources[0]:
            stamp = item.timestamp
            if last is not None and np.isfinite(stamp) and np.isfinite(last):
                intervals.append(stamp - last)
            last = stamp if np.isfinite(stamp) else last
            tolerance = self._tolerance(intervals)
            frames = [item] + [self._nearest(k, it, stamp, tolerance) if np.isfinite(stamp)
                               else None for k, it in enumerate(others)]
            yield FusedItem(item.index, stamp, frames)
        for k, (source, it) in enumerate(zip(self.sources[1:], others)):
            # what the other sources hold past the last step (a camera goes on: not waited for)
            self.report.unmatched[k] += (self._pending[k] is not None) + (
                0 if source.live else sum(1 for _ in it))

    def _nearest(self, k, frames, stamp, tolerance):
        """Source ``k``'s frame nearest ``stamp`` within ``tolerance``, or None; the frames
        before it are counted unmatched, and the first after it is kept for the next step
        unless it is this step's."""
        best = None
        while not self._done[k]:
            if self._pending[k] is None:
                try:
                    self._pending[k] = next(frames)
                except StopIteration:
                    self._done[k] = True
                    break
            candidate = self._pending[k]
            t = candidate.timestamp
            if np.isfinite(t) and t > stamp:
                # the first frame after the step: this step's if nearer than the one before
                if t <= stamp + tolerance and (best is None or t - stamp < stamp - best.timestamp):
                    self.report.unmatched[k] += best is not None
                    best, self._pending[k] = candidate, None
                break
            self._pending[k] = None
            if not np.isfinite(t) or t < stamp - tolerance:
                self.report.unmatched[k] += 1
            else:
                self.report.unmatched[k] += best is not None
                best = candidate
        if best is not None:
            self.report.matched[k] += 1
        return best

    def _tolerance(self, intervals):
        if self.tolerance is not None:
            return self.tolerance
        if not intervals:
            return 0.05
        self.report.tolerance = 0.5 * float(np.median(intervals[-50:]))
        return self.report.tolerance


def match_times(primary, other, tolerance=None):
    """For each time of ``primary`` (n,), the index of the nearest time of ``other`` within
    ``tolerance`` (default: half the primary's median interval), or -1."""
    primary, other = np.asarray(primary, float), np.asarray(other, float)
    if tolerance is None:
        tolerance = 0.5 * float(np.median(np.diff(primary))) if len(primary) > 1 else np.inf
    if not len(other):
        return np.full(len(primary), -1)
    right = np.clip(np.searchsorted(other, primary), 1, len(other) - 1) if len(other) > 1 else \
        np.zeros(len(primary), int)
    left = np.maximum(right - 1, 0)
    pick = np.where(np.abs(other[left] - primary) <= np.abs(other[right] - primary), left, right)
    return np.where(np.abs(other[pick] - primary) <= tolerance, pick, -1)


def fuse_clouds(clouds, cameras, focal):
    """One cloud (m, 3), robot frame, of several cameras' arm clouds (see the module).

    Parameters
    ----------
    clouds : list of ndarray (n_i, 3), robot frame
    cameras : list of ndarray (4, 4)
        Each cloud's cam2robot.
    focal : list of float, pixels
        Each camera's focal length.
    """
    from o3dtrack.calibrate import depth_noise

    clouds = [np.asarray(c, float) for c in clouds]
    if len(clouds) == 1:
        return clouds[0]
    depth = [(c - T[:3, 3]) @ T[:3, :3][:, 2] for c, T in zip(clouds, cameras)]
    spacing = max(float(np.median(z)) / f for z, f in zip(depth, focal) if len(z))
    weights = np.concatenate([1.0 / np.maximum(z, 0.1) ** 4 / depth_noise(1.0, f) ** 2
                              for z, f in zip(depth, focal)])
    points = np.concatenate(clouds)
    cells = np.floor(points / spacing).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, cell = np.unique(key, return_inverse=True)
    total = np.bincount(cell, weights)
    return np.stack([np.bincount(cell, weights * points[:, j]) / total for j in range(3)], axis=1)


def fused_run(runs, poses):
    """A training run seen by several cameras as the fused tracker sees it.

    Parameters
    ----------
    runs : list of (Recording, clouds, angles)
        Each camera's recording of the same run and its arm clouds (robot frame).
    poses : list of ndarray (4, 4)
        Each camera's cam2robot.

    Returns
    -------
    fused : list of ndarray (m_i, 3), float32
        One cloud per frame of the first run: its cloud and every other camera's cloud of the same
        moment (:func:`match_times`), fused.
    matched : list of int
        For each other camera, how many of the first run's frames it had a frame for.
    """
    rec, clouds, _ = runs[0]
    matches = [match_times(rec.timestamps, r.timestamps) for r, _, _ in runs[1:]]
    focal = [float(r.K[0, 0]) for r, _, _ in runs]
    fused = []
    for i, cloud in enumerate(clouds):
        parts = [(cloud, poses[0], focal[0])]
        parts += [(runs[k + 1][1][m[i]], poses[k + 1], focal[k + 1])
                  for k, m in enumerate(matches) if m[i] >= 0]
        fused.append(fuse_clouds(*zip(*parts)).astype(np.float32))
    return fused, [int((m >= 0).sum()) for m in matches]


#: an estimate this many standard deviations of its difference from the median of a moment's
#: estimates away from it is left out of their combination: a fit that is merely noisy seldom
#: gets so far, and a lost one does
OUTLIER_SPREADS = 3.0


def combine_estimates(estimates, spreads):
    """One estimate of several of the same moment, angle by angle: the mean of those within
    ``OUTLIER_SPREADS`` of the median, each weighted by one over its spread squared (all of them
    where none is within).

    An estimate's distance from the median is measured in the spread of that difference: its
    own spread and the median's (the middle estimate's, or that of the mean of the middle two),
    added in quadrature. So a fit far better than the others is not left out for differing from
    them by their errors, and two fits that disagree are both kept: which of them is wrong, two
    cannot tell.

    Parameters
    ----------
    estimates : ndarray, shape (k, 3)
    spreads : ndarray, shape (k, 3)
        Each estimate's typical error per angle (``GraphModel.spread_at``).
    """
    estimates, spreads = np.asarray(estimates, float), np.asarray(spreads, float)
    order = np.argsort(estimates, axis=0)
    middle = np.take_along_axis(spreads, order[[(len(order) - 1) // 2, len(order) // 2]], axis=0)
    centre_spread = np.hypot(*middle) / 2 if len(order) % 2 == 0 else middle[0]
    off = np.abs(estimates - np.median(estimates, axis=0))
    keep = off <= OUTLIER_SPREADS * np.hypot(spreads, centre_spread)
    keep |= ~keep.any(axis=0)
    weights = keep / np.maximum(spreads, 1e-9) ** 2  # a spread of 0: a floor, not a division by 0
    return (weights * estimates).sum(axis=0) / weights.sum(axis=0)


def combine_at_pose(estimates, models):
    """:func:`combine_estimates` of the estimates (k, 3) of ``models``, each weighed by its
    spread near the pose they put the arm in (their median; ``spread_at``)."""
    estimates = np.asarray(estimates, float)
    pose = np.median(estimates, axis=0)
    return combine_estimates(estimates, [m.spread_at(pose) for m in models])


def _nearest_assignment(positions, targets):
    """For each position, a different target index, nearest pairs first."""
    distance = np.linalg.norm(np.asarray(positions)[:, None] - np.asarray(targets)[None], axis=2)
    order = np.full(len(positions), -1)
    for flat in np.argsort(distance, axis=None):
        i, k = np.unravel_index(flat, distance.shape)
        if order[i] < 0 and k not in order:
            order[i] = k
    return order


def fit_fused_graph(model, runs, poses, *, members=None, **fit_options):
    """Fit a GraphModel for several cameras' clouds fused: the shape learned from each camera's
    own clouds, the graph and its correction on the fused ones (:func:`fused_run`), and a model
    per camera on its own clouds (``members``, fitted here unless given, each as ``train graph``
    fits one camera). The Kalman smoother is fitted on the combined estimates of the training
    run, as the fused tracker makes them. ``fit_options`` go to ``GraphModel.fit`` (progress,
    log). Returns the model and the matched-frame counts."""
    from o3dtrack.models import GraphModel, fit_smoother

    fused, matched = fused_run(runs, poses)
    rec, _, truth = runs[0]
    views = ([c for _, cs, _ in runs for c in cs], np.concatenate([t for _, _, t in runs]),
             np.concatenate([np.tile(p[:3, 3], (len(cs), 1)) for p, (_, cs, _) in zip(poses, runs)]))
    # no timestamps: the smoother of the fused fit alone would be replaced by that of the
    # combined estimates below, unused
    model.fit(fused, truth, viewpoint=np.array([p[:3, 3] for p in poses]),
              views=views, **fit_options)
    if members is None:
        log = fit_options.get("log") or (lambda line: None)
        members = []
        for k, ((r, clouds, angles), pose) in enumerate(zip(runs, poses)):
            log(f"camera {k + 1} of {len(runs)}'s own model")
            members.append(GraphModel(model.arm, **model.config, correction=model.correction,
                                      shape=model.shape).fit(
                clouds, angles, timestamps=r.timestamps, viewpoint=pose[:3, 3],
                progress=fit_options.get("progress")))
    model.members_ = list(members)
    frames = _run_frames(runs, len(fused))
    combined = _combined_run(model, [model.train_predicted_] +
                             [m.train_predicted_ for m in members], frames)
    # a combined estimate carries the fused fit's residual (FusedTracker), and is trusted by it
    model.smoother_ = fit_smoother(combined, rec.timestamps, truth=truth,
                                   residuals=model.train_residual_)
    use = np.isfinite(combined).all(axis=1) & np.isfinite(truth).all(axis=1)
    model.metrics_["train_mae_deg_combined"] = np.degrees(
        np.abs(combined[use] - truth[use]).mean(axis=0)).round(3).tolist()
    # the monitor judges the combined estimate, not the fused fit alone
    model.set_divergence_tail(combined, truth, rec.timestamps, model.train_residual_, fused)
    return model, matched


def _run_frames(runs, n):
    """For each of the first ``n`` frames of a training run's first camera: the index of the
    fused cloud (the same frame) and of each camera's own frame of the same moment
    (:func:`match_times`, -1 where it has none), one array per estimate that is combined."""
    rec = runs[0][0]
    return [np.arange(n), np.arange(n)] + \
        [match_times(rec.timestamps[:n], r.timestamps) for r, _, _ in runs[1:]]


def _combined_run(model, predicted, frames):
    """The fused tracker's estimates of a training run's frames: the fused model's and each
    member's predictions (``predicted``: the fused clouds', then each camera's own frames'),
    picked by ``frames`` (:func:`_run_frames`) and combined, NaN where none was made."""
    models = [model] + list(model.members_)
    combined = np.full((len(frames[0]), 3), np.nan)
    for i in range(len(combined)):
        here = [(p[f[i]], m) for p, f, m in zip(predicted, frames, models)
                if 0 <= f[i] < len(p) and np.isfinite(p[f[i]]).all()]
        if here:
            combined[i] = combine_at_pose(*zip(*here))
    return combined


def fit_fused_cnn(model, runs, poses, members, *, every=1, shape=None, progress=None,
                  log=None):
    """Train a CnnModel on several cameras' clouds fused (:func:`fused_run`), with ``members``,
    the network of the cameras' own clouds once per camera (``CnnModel.for_camera``, in the
    order of ``runs``), whose estimates the fused tracker combines with its own.

    The fused network starts from the members' trained network: it learns the same arm from
    one cloud per moment where that one learnt from one per camera and moment, and trained from
    scratch on the demo's runs it came out no better than a single camera. It goes on at a
    share of the peak rate (``TrainConfig.start_lr_share``), which keeps more of what the
    members' network learnt than the full rate's warm-up does. The Kalman smoother is
    fitted on the combined estimates of the training run, and the divergence tail the monitor's
    thresholds may take is measured on them. With ``shape`` (an ArmShape, see
    ``pipeline.bending_links``) the fused clouds are bent in training. ``progress`` and ``log``
    go to ``CnnModel.fit``. Returns the model and the matched-frame counts."""
    from o3dtrack.models import fit_smoother
    from o3dtrack.pipeline import bending_links, training_set

    fused, matched = fused_run(runs, poses)
    rec, _, truth = runs[0]
    clouds, angles = training_set([(fused, truth)], every=every)
    links = None if shape is None else bending_links(model.arm, clouds, angles, shape=shape)[0]
    model.fit(clouds, angles, links=links, initial=members[0].net_, progress=progress, log=log)
    model.members_ = list(members)
    if log is not None:
        log("the combined estimates of the training run, for the smoother and the monitor")
    frames = _run_frames(runs, len(fused))
    # each camera's frames up to the last one matched to the run's
    own = [m.predict_run(clouds[:f.max(initial=-1) + 1])
           for m, (_, clouds, _), f in zip(members, runs, frames[1:])]
    combined = _combined_run(model, [model.predict_run(fused)] + own, frames)
    model.smoother_ = fit_smoother(combined, rec.timestamps)
    # the monitor judges the combined estimate, not the fused network alone
    model.set_divergence_tail(combined, truth, rec.timestamps, fused)
    return model, matched


class FusedTracker:
    """One model tracking the merged cloud of several calibrated cameras.

    Parameters
    ----------
    model : a fitted GraphModel or CnnModel
    cameras : list of o3dtrack.pipeline.Camera
    """

    def __init__(self, model, cameras, *, cnn_backend="native"):
        from o3dtrack.pipeline import make_tracker

        self.model, self.cameras, self.arm = model, list(cameras), model.arm
        self.tracker = make_tracker(model, self.cameras[0], cnn_backend=cnn_backend)
        self.names = [c.name for c in self.cameras]
        members = getattr(model, "members_", None) or []
        # each camera's own model, where the fused model has one per camera (and every model
        # knows its spread, to weigh its estimates by): the one trained from nearest where the
        # camera stands, so that the sources may come in any order
        self.members = []
        spreads = [model.spread] + [m.spread for m in members]
        if len(members) == len(self.cameras) and all(s is not None for s in spreads):
            trained_at = np.array([m.viewpoint_ for m in members])
            order = _nearest_assignment([c.cam2robot[:3, 3] for c in self.cameras], trained_at)
            self.members = [make_tracker(members[k], c, cnn_backend=cnn_backend)
                            for k, c in zip(order, self.cameras)]

    def reset(self):
        self.tracker.reset()
        for member in self.members:
            member.reset()

    def track(self, item):
        """The merged cloud of a time step (None when no camera had depth) and its estimate,
        with the names of the cameras that contributed (``TrackResult.cameras``)."""
        clouds, used = [], []
        for camera, frame in zip(self.cameras, item.frames):
            if frame is None or isinstance(frame, BadFrame) or not (frame.depth > 0).any():
                continue
            clouds.append((camera.cloud(frame), camera.cam2robot, float(frame.K[0, 0])))
            used.append(camera)
        if not clouds:
            bad = item.frames[0] is not None and isinstance(item.frames[0], BadFrame)
            return None, TrackResult("bad_frame" if bad else "no_depth", cameras="")
        points = fuse_clouds(*zip(*clouds))
        if hasattr(self.tracker, "fitter"):
            self.tracker.fitter.viewpoint = np.array([c.cam2robot[:3, 3] for c in used])
        result = self.tracker.estimate(points)
        if self.members:
            result = self._combined(result, [cloud for cloud, _, _ in clouds], used)
        return points, replace(result, cameras="+".join(c.name for c in used))

    def _combined(self, fused, clouds, used):
        """The fused estimate combined with each contributing camera's own."""
        own = dict(zip((c.name for c in used), clouds))
        results = [(fused, self.model)]
        for camera, member in zip(self.cameras, self.members):
            if camera.name not in own:
                member.reset()  # its warm start is of a frame long gone
                continue
            results.append((member.estimate(own[camera.name]), member.model))
        ok = [(r.angles, model) for r, model in results if r.status == "ok"]
        if not ok:
            return fused
        return TrackResult.from_angles(combine_at_pose(*zip(*ok)), self.arm, fused.residual)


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
    import tempfile
    from pathlib import Path

    from o3dtrack.io.sources import FolderSource
    from o3dtrack.metrics import result_errors
    from o3dtrack.pipeline import Camera, make_tracker
    from o3dtrack.tracking import track_source

    log = log or (lambda line: None)
    cameras = [Camera.load(c, arm) for c in calibs]
    truth = np.radians(recordings[0].state_at()[0])
    toward = {c.name: float(np.degrees(np.arctan2(c.cam2robot[1, 3], c.cam2robot[0, 3])) + 90)
              for c in cameras}
    pointing = {name: np.abs(np.degrees(truth[:, 0]) - b) < pointing_deg
                for name, b in toward.items()}
    runs = [(camera.name, [FolderSource(rec.path)], make_tracker(model, camera), model)
            for rec, camera, model in zip(recordings, cameras, single_models)]
    runs.append(("+".join(c.name for c in cameras), [FolderSource(r.path) for r in recordings],
                 FusedTracker(fused_model, cameras), fused_model))
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, sources, tracker, model in runs:
            log(f"tracking {name}")
            source = sources[0] if len(sources) == 1 else MatchedSources(sources)
            run = track_source(source, tracker, Path(tmp) / "t.csv", smoother=model.smoother_)
            stamps = np.array([t for _, t in run.frames])
            here = np.radians(recordings[0].state_at(stamps)[0])
            out.append({"cameras": name, "errors": result_errors(run.final, here, arm),
                        "pointing": {c: result_errors(run.final, here, arm, mask[:len(here)])
                                     for c, mask in pointing.items()},
                        "ms": 1000 * run.seconds / max(len(run.frames), 1)})
    return out


@dataclass
class CrossCheck:
    """How two calibrated cameras agree on the arm: over frames of the same moment, the
    distance from each camera's arm points to the other's, where both see the same surface.

    Attributes
    ----------
    frames : int
    distance_mm : float
        Mean distance between the two clouds on their common surface.
    offset_mm : ndarray, shape (3,)
        The shift that best lays the second camera's points onto the first's there (robot
        frame; the median over the frames): a calibration error shows as a steady offset,
        noise does not.
    spacing_mm : float
        The clouds' own point spacing (median distance to the nearest neighbour in one cloud),
        what "the same surface" is measured against.
    """

    frames: int
    distance_mm: float
    offset_mm: np.ndarray
    spacing_mm: float

    def describe(self, first, second):
        x, y, z = self.offset_mm
        return (f"{first} and {second} over {self.frames} frames: the arm clouds are "
                f"{self.distance_mm:.1f} mm apart where both see it (their point spacing "
                f"{self.spacing_mm:.1f} mm), offset ({x:.1f}, {y:.1f}, {z:.1f}) mm")


def cross_check(recordings, cameras, *, frames=30):
    """Two calibrated cameras' arm clouds compared on matched frames (:class:`CrossCheck`).

    A point of one cloud is on the common surface where the other cloud has a point within
    three times the clouds' own point spacing; the distance is averaged there, and the offset
    is found by pairing the points again after each shift (a few ICP steps, translation only).
    """
    from scipy.spatial import cKDTree

    from o3dtrack.io.recording import evenly_spaced

    first, second = recordings
    match = match_times(first.timestamps, second.timestamps)
    index = [i for i in np.flatnonzero(match >= 0)]
    index = [index[k] for k in evenly_spaced(len(index), frames)] if index else []
    gaps, offsets, spacings, used = [], [], [], 0
    for i in index:
        a = cameras[0].cloud(first.frame(int(i), mask=False, color=False))
        b = cameras[1].cloud(second.frame(int(match[i]), mask=False, color=False))
        if len(a) < 20 or len(b) < 20:
            continue
        tree_a, tree_b = cKDTree(a), cKDTree(b)
        spacing = float(np.median(tree_a.query(a, k=2)[0][:, 1]))
        distance, _ = tree_b.query(a)
        common = distance < 3 * spacing
        if common.sum() < 10:
            continue
        # the offset: nearest pairs alone shrink it toward zero, so re-pair after each shift
        offset = np.zeros(3)
        for _ in range(10):
            shifted, nearest = tree_b.query(a - offset)
            near = shifted < 3 * spacing
            if near.sum() < 10:
                break
            offset = (a[near] - b[nearest[near]]).mean(axis=0)
        used += 1
        spacings.append(spacing)
        gaps.append(distance[common])
        offsets.append(offset)
    if not used:
        from o3dtrack.calibrate import CalibrationError

        raise CalibrationError("the two cameras never see the same part of the arm at the same "
                               "time in these recordings")
    return CrossCheck(used, 1000 * float(np.mean(np.concatenate(gaps))),
                      1000 * np.median(offsets, axis=0),
                      1000 * float(np.median(spacings)))
