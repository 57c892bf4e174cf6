"""The trackers: background mask -> cloud in the robot frame -> estimator (graph fit + correction,
or the sparse CNN).

A model is a directory with ``manifest.json`` (kind, version, configuration, metrics): a graph
model keeps its correction in ``correction.npz``, a CNN model its weights in
``weights.safetensors``. :func:`load_tracker` builds the right tracker from either.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o3dtrack import __version__
from o3dtrack.cloud import arm_cloud
from o3dtrack.correction import CORRECTIONS, load_correction
from o3dtrack.errors import O3dTrackError
from o3dtrack.graphfit import GraphFitter


class ModelError(O3dTrackError, ValueError):
    """A model directory is missing, of another kind, or unreadable."""


@dataclass
class TrackResult:
    """One frame's estimate: angles (3,) radians, tool (3,) metres, or a status other than 'ok'."""

    status: str
    angles: np.ndarray | None = None
    tool: np.ndarray | None = None
    residual: float | None = None


class _Tracker:
    """What both trackers share: a frame's arm cloud in the robot frame, and ``track`` =
    ``estimate(cloud(frame))``; subclasses give ``estimate(points) -> TrackResult``."""

    def cloud(self, frame):
        """The frame's arm cloud (n, 3), metres, robot frame."""
        return arm_cloud(frame, self.background.predict(frame), self.cam2robot)

    def track(self, frame):
        if not (frame.depth > 0).any():
            return TrackResult("no_depth")
        return self.estimate(self.cloud(frame))


class GraphTracker(_Tracker):
    """Frame-by-frame tracking with the graph fit and its learnt correction.

    Parameters
    ----------
    arm : o3dtrack.robot.ArmModel
    cam2robot : ndarray, shape (4, 4)
    background : fitted background subtractor
    config : dict
        GraphFitter parameters (n_kmeans, n_graph).
    correction : a fitted o3dtrack.correction model, or None
    """

    def __init__(self, arm, cam2robot, background, config=None, correction=None):
        self.arm, self.cam2robot, self.background = arm, cam2robot, background
        self.config = {"n_kmeans": 40, "n_graph": 4, **(config or {})}
        self.fitter = GraphFitter(arm, **self.config)
        self.correction = correction
        self.smoother = None

    def raw(self, points):
        """The uncorrected fit of a cloud (robot frame), or None when too few points."""
        centres = self.fitter.centres(points)
        if centres is None:
            self.fitter.reset()
            return None
        return self.fitter.fit_centres(centres)

    def correct(self, fit):
        """A TrackResult from a GraphFit: corrected, clipped to the limits, with the tool point."""
        angles = fit.angles
        if self.correction is not None:
            angles = self.correction.predict(angles[None])[0]
        angles = np.clip(angles, self.arm.limits[:, 0], self.arm.limits[:, 1])
        return TrackResult("ok", angles, self.arm.tool_from_angles(angles), fit.residual)

    def estimate(self, points):
        """A TrackResult from a cloud (robot frame)."""
        fit = self.raw(points)
        return TrackResult("no_arm") if fit is None else self.correct(fit)


def clouds_from_recording(recording, cam2robot, background, *, progress=None):
    """Every frame's arm cloud in the robot frame, with the robot state at the frame.

    Returns
    -------
    clouds : list of ndarray, each (n_i, 3), float32, metres
    angles : ndarray, shape (n, 3), radians (NaN outside the robot log)
    inside : ndarray, shape (n,), bool
        Frames with a robot state.
    """
    truth, inside = recording.state_at()
    clouds = []
    for frame in recording:
        points = arm_cloud(frame, background.predict(frame), cam2robot)
        clouds.append(points.astype(np.float32))
        if progress is not None:
            progress(frame.index + 1)
    return clouds, np.radians(truth), inside


class CnnTracker(_Tracker):
    """Frame-by-frame tracking with the sparse CNN.

    Parameters
    ----------
    arm : o3dtrack.robot.ArmModel
    cam2robot : ndarray, shape (4, 4)
    background : fitted background subtractor
    net, coder : from :func:`o3dtrack.cnn.train.load_cnn_model`
    min_points : int
        Fewer arm points than this is a ``no_arm`` frame.
    backend : {'native', 'spconv'}
        The sparse layers that run the network: o3dtrack's own, or spconv's (same weights).
    """

    def __init__(self, arm, cam2robot, background, net, coder, min_points=80, backend="native"):
        self.arm, self.cam2robot, self.background = arm, cam2robot, background
        self.coder = coder
        if backend == "spconv":
            from o3dtrack.cnn.spconv_backend import SpconvArmNet

            net = SpconvArmNet(net).eval()
        elif backend != "native":
            raise ValueError(f"Expected backend 'native' or 'spconv', got {backend!r}")
        self.net = net
        self.min_points = min_points

    def estimate(self, points):
        """A TrackResult from a cloud (robot frame)."""
        import torch

        if len(points) < self.min_points:
            return TrackResult("no_arm")
        x, headings = self.coder.inputs([points])
        with torch.inference_mode():
            out = self.net(x).numpy()
        angles = np.clip(self.coder.angles(out, headings)[0], self.arm.limits[:, 0],
                         self.arm.limits[:, 1])
        return TrackResult("ok", angles, self.arm.tool_from_angles(angles))


def fit_run(fitter, clouds, *, progress=None):
    """Raw graph fits of consecutive clouds (warm-started frame to frame).

    Returns
    -------
    angles : ndarray, shape (n, 3), radians, NaN where a cloud had too few points
    seconds : ndarray, shape (n,)
        Time of each frame's k-means + fit.
    """
    angles = np.full((len(clouds), 3), np.nan)
    seconds = np.zeros(len(clouds))
    fitter.reset()
    for i, points in enumerate(clouds):
        start = time.perf_counter()
        centres = fitter.centres(points)
        if centres is not None:
            angles[i] = fitter.fit_centres(centres).angles
            seconds[i] = time.perf_counter() - start
        else:
            fitter.reset()
        if progress is not None:
            progress(i + 1)
    return angles, seconds


def train_graph(clouds, truth, arm, *, config=None, correction="huber", timestamps=None,
                progress=None):
    """Fit the graph over a training run's clouds and learn the correction against its robot log.

    Parameters
    ----------
    clouds : list of ndarray (n_i, 3), robot frame, consecutive frames
    truth : ndarray, shape (n, 3), radians, NaN where the robot log has no state
    correction : str
        A key of ``o3dtrack.correction.CORRECTIONS``.
    timestamps : ndarray, shape (n,), seconds, optional
        Frame times: with them, a Kalman smoother is fitted on the corrected training fits.

    Returns
    -------
    GraphTracker, dict
        The tracker's parts (no camera attached) with its correction, and training metrics (degrees).
    """
    tracker = GraphTracker(arm, None, None, config)
    raw, _ = fit_run(tracker.fitter, clouds, progress=progress)
    use = np.isfinite(raw).all(axis=1) & np.isfinite(truth).all(axis=1)
    if use.sum() < 20:
        raise ModelError(f"only {use.sum()} training frames with an arm and a robot state; "
                         "need at least 20 to train")
    tracker.correction = CORRECTIONS[correction]().fit(raw[use], truth[use])
    if timestamps is not None:
        fitted = np.isfinite(raw).all(axis=1)
        predicted = np.full_like(raw, np.nan)
        predicted[fitted] = tracker.correction.predict(raw[fitted])
        tracker.smoother = fit_smoother(predicted, np.asarray(timestamps))
    raw, target = raw[use], truth[use]
    corrected = tracker.correction.predict(raw)
    metrics = {"frames": int(use.sum()), "correction": correction,
               "train_mae_deg_raw": np.degrees(np.abs(raw - target).mean(axis=0)).round(3).tolist(),
               "train_mae_deg_corrected":
                   np.degrees(np.abs(corrected - target).mean(axis=0)).round(3).tolist()}
    return tracker, metrics


def save_graph_model(path, tracker, *, training):
    """Write a graph model directory (manifest.json + correction.npz)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tracker.correction.save(path / "correction.npz")
    if tracker.smoother is not None:
        tracker.smoother.save(path / SMOOTHER)
    manifest = {"kind": "graph", "o3dtrack_version": __version__, "config": tracker.config,
                "input_frame": "robot", "training": training}
    (path / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return path


SMOOTHER = "kalman.json"
_SMOOTHER_FRAMES = 1500  # consecutive training frames the smoother's EM sees


def fit_smoother(predicted, timestamps):
    """A KalmanSmoother fitted by EM on a model's predictions over its training run.

    Parameters
    ----------
    predicted : ndarray, shape (n, 3), radians, NaN where the model gave none
    timestamps : ndarray, shape (n,), seconds
    """
    from o3dtrack.smoothing import KalmanSmoother

    dt = float(np.median(np.diff(timestamps))) if len(timestamps) > 1 else 1 / 30
    return KalmanSmoother(dt=dt).fit(predicted[:_SMOOTHER_FRAMES])


def fit_cnn_smoother(net, coder, clouds, timestamps, min_points=80):
    """A KalmanSmoother fitted on a CNN's predictions over consecutive training clouds."""
    from o3dtrack.cnn.train import predict_angles

    n = min(len(clouds), _SMOOTHER_FRAMES)
    has = np.array([len(c) >= min_points for c in clouds[:n]])
    predicted = np.full((n, 3), np.nan)
    predicted[has] = predict_angles(net, coder, [c for c, h in zip(clouds[:n], has) if h])
    return fit_smoother(predicted, np.asarray(timestamps)[:n])


def smoothed(results, smoother, arm, timestamps=None):
    """Offline: the results of a whole run with the angles of the ok frames smoothed."""
    angles = np.array([r.angles if r.status == "ok" else np.full(3, np.nan) for r in results])
    if not len(results) or not np.isfinite(angles).any():
        return list(results)
    out = smoother.smooth(angles.reshape(-1, 3), timestamps)
    out = np.clip(out, arm.limits[:, 0], arm.limits[:, 1])
    return [TrackResult("ok", a, arm.tool_from_angles(a), r.residual) if r.status == "ok" else r
            for r, a in zip(results, out)]


def filtered(result, online, arm, timestamp=None):
    """Online: one frame's result after the Kalman update (misses update with no observation)."""
    angles = online.update(result.angles if result.status == "ok" else None, timestamp)
    if result.status != "ok":
        return result
    angles = np.clip(angles, arm.limits[:, 0], arm.limits[:, 1])
    return TrackResult("ok", angles, arm.tool_from_angles(angles), result.residual)


def load_smoother(path):
    """The KalmanSmoother stored with a model, or None if it has none."""
    from o3dtrack.smoothing import KalmanSmoother

    file = Path(path) / SMOOTHER
    return KalmanSmoother.load(file) if file.is_file() else None


def read_manifest(path):
    """The manifest.json of a model directory, as a dict."""
    path = Path(path)
    try:
        manifest = json.loads((path / "manifest.json").read_text())
    except FileNotFoundError:
        raise ModelError(f"{path}: no manifest.json (not a model directory)") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}/manifest.json: unreadable ({exc})") from None
    if not isinstance(manifest, dict) or "kind" not in manifest:
        raise ModelError(f"{path}/manifest.json: no model kind")
    return manifest


def load_tracker(path, arm, cam2robot, background, *, cnn_backend="native"):
    """The tracker of a model directory, graph or CNN, for one calibrated camera."""
    manifest = read_manifest(path)
    if manifest["kind"] == "graph":
        config, correction = load_graph_model(path, manifest)
        return GraphTracker(arm, cam2robot, background, config, correction)
    if manifest["kind"] == "cnn":
        from o3dtrack.cnn.train import load_cnn_model

        net, coder, _ = load_cnn_model(path, manifest)
        return CnnTracker(arm, cam2robot, background, net, coder, backend=cnn_backend)
    raise ModelError(f"{path}: unknown model kind {manifest['kind']!r} (expected graph or cnn)")


def load_graph_model(path, manifest=None):
    """(config, correction) of a graph model directory (its manifest, if already read)."""
    path = Path(path)
    manifest = read_manifest(path) if manifest is None else manifest
    if manifest.get("kind") != "graph":
        raise ModelError(f"{path}: a {manifest.get('kind')!r} model, not a graph model")
    return manifest["config"], load_correction(path / "correction.npz")
