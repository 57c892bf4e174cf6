"""The tracker: background mask -> cloud in the robot frame -> graph fit -> correction.

A graph model is a directory: ``manifest.json`` (kind, version, configuration, metrics) and
``correction.npz``. Training runs the fit over a training recording and learns the correction
against its robot log.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from o3dtrack import __version__
from o3dtrack.cloud import arm_cloud
from o3dtrack.correction import HuberNystroem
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


class GraphTracker:
    """Frame-by-frame tracking with the graph fit and its learnt correction.

    Parameters
    ----------
    arm : o3dtrack.robot.ArmModel
    cam2robot : ndarray, shape (4, 4)
    background : fitted background subtractor
    config : dict
        GraphFitter parameters (n_kmeans, n_graph).
    correction : HuberNystroem or None
    """

    def __init__(self, arm, cam2robot, background, config=None, correction=None):
        self.arm, self.cam2robot, self.background = arm, cam2robot, background
        self.config = {"n_kmeans": 40, "n_graph": 4, **(config or {})}
        self.fitter = GraphFitter(arm, **self.config)
        self.correction = correction

    def raw(self, frame):
        """The uncorrected fit of a frame: (status, GraphFit or None)."""
        if not (frame.depth > 0).any():
            return "no_depth", None
        points = arm_cloud(frame, self.background.predict(frame), self.cam2robot)
        if len(points) < 2 * self.fitter.n_kmeans:
            self.fitter.reset()
            return "no_arm", None
        return "ok", self.fitter.fit(points)

    def track(self, frame):
        status, fit = self.raw(frame)
        if fit is None:
            return TrackResult(status)
        angles = fit.angles
        if self.correction is not None:
            angles = self.correction.predict(angles[None])[0]
        angles = np.clip(angles, self.arm.limits[:, 0], self.arm.limits[:, 1])
        return TrackResult("ok", angles, self.arm.tool_from_angles(angles), fit.residual)


def train_graph(recording, arm, cam2robot, background, *, config=None, progress=None):
    """Fit the graph over a training recording and learn the correction against its robot log.

    Returns
    -------
    GraphTracker, dict
        The tracker with its correction, and training metrics (degrees).
    """
    tracker = GraphTracker(arm, cam2robot, background, config)
    truth, inside = recording.state_at()
    raw, target = [], []
    for frame in recording:
        status, fit = tracker.raw(frame)
        if fit is not None and inside[frame.index]:
            raw.append(fit.angles)
            target.append(np.radians(truth[frame.index]))
        if progress is not None:
            progress(frame.index + 1)
    if len(raw) < 20:
        raise ModelError(f"{recording.path}: only {len(raw)} frames with an arm and a robot state; "
                         "need at least 20 to train")
    raw, target = np.array(raw), np.array(target)
    tracker.correction = HuberNystroem().fit(raw, target)
    corrected = tracker.correction.predict(raw)
    metrics = {"frames": len(raw),
               "train_mae_deg_raw": np.degrees(np.abs(raw - target).mean(axis=0)).round(3).tolist(),
               "train_mae_deg_corrected":
                   np.degrees(np.abs(corrected - target).mean(axis=0)).round(3).tolist()}
    return tracker, metrics


def save_graph_model(path, tracker, *, training):
    """Write a graph model directory (manifest.json + correction.npz)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tracker.correction.save(path / "correction.npz")
    manifest = {"kind": "graph", "o3dtrack_version": __version__, "config": tracker.config,
                "input_frame": "robot", "training": training}
    (path / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def load_graph_model(path):
    """(config, correction) of a graph model directory."""
    path = Path(path)
    try:
        manifest = json.loads((path / "manifest.json").read_text())
    except FileNotFoundError:
        raise ModelError(f"{path}: no manifest.json (not a model directory)") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}/manifest.json: unreadable ({exc})") from None
    if manifest.get("kind") != "graph":
        raise ModelError(f"{path}: a {manifest.get('kind')!r} model, not a graph model")
    return manifest["config"], HuberNystroem.load(path / "correction.npz")
