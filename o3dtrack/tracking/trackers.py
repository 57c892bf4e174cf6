"""The trackers: a calibrated camera's arm cloud in the robot frame
(``o3dtrack.vision.camera.Camera``) -> a fitted model's estimate (graph fit + correction, or the
sparse CNN), from one camera or several as one observer.

A tracker binds a fitted model (``o3dtrack.tracking.models``) to a camera; :func:`make_tracker`
picks the tracker of the model's kind, :func:`tracker_for` the one for one camera or several.

:class:`FusedTracker` tracks the clouds of a time step's frames (``o3dtrack.io.matching``) merged
into one (``o3dtrack.vision.cloud.fuse_clouds``) with one model; the graph fit learns which
surface samples can be seen from the positions of the cameras that contributed. A fused model
also holds one model per camera (``o3dtrack.tracking.fusion`` fits them): each camera's own cloud
is tracked with its own, and the estimates are combined with the fused one. The fits' errors
differ from one another more than they agree, and each counts by its error near the pose
(``o3dtrack.estimators.combine.combine_at_pose``), learned from its training run
(``o3dtrack.estimators.errormap``): a camera the arm points at sees it end-on and reads it poorly,
and the fits of the cameras that see it side-on then count more.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from o3dtrack.estimators.combine import combine_at_pose
from o3dtrack.io.result import TrackResult
from o3dtrack.io.sources import BadFrame
from o3dtrack.vision.cloud import MIN_ARM_POINTS, fuse_clouds


class _Tracker:
    """What both trackers share: a frame's cloud from the camera, ``track`` = its cloud and
    ``estimate(cloud(frame))``; subclasses give ``estimate(points) -> TrackResult``."""

    def __init__(self, model, camera):
        self.model, self.camera, self.arm = model, camera, model.arm

    def cloud(self, frame):
        return self.camera.cloud(frame)

    def track(self, frame):
        """A frame's arm cloud (None when the frame has no depth at all) and its estimate."""
        if not (frame.depth > 0).any():
            return None, TrackResult("no_depth")
        points = self.cloud(frame)
        return points, self.estimate(points)

    def reset(self):
        """Forget the previous frames (a new run starts)."""


class GraphTracker(_Tracker):
    """Frame-by-frame tracking with the graph fit (warm-started) and its learnt correction.

    Parameters
    ----------
    model : o3dtrack.tracking.models.GraphModel, fitted
    camera : Camera
    """

    def __init__(self, model, camera):
        super().__init__(model, camera)
        self.fitter = model.fitter(viewpoint=camera.cam2robot[:3, 3])

    def reset(self):
        self.fitter.reset()

    def raw(self, points):
        """The uncorrected fit of a cloud (robot frame), or None when too few points."""
        fit = self.fitter.fit_cloud(points) if len(points) >= MIN_ARM_POINTS else None
        if fit is None:
            self.fitter.reset()
        return fit

    def correct(self, fit):
        """A TrackResult from a GraphFit: corrected, clipped to the limits, with the tool point."""
        return TrackResult.from_angles(self.model.correct(fit.angles), self.arm, fit.residual)

    def estimate(self, points):
        """A TrackResult from a cloud (robot frame)."""
        fit = self.raw(points)
        return TrackResult("no_arm") if fit is None else self.correct(fit)


class CnnTracker(_Tracker):
    """Frame-by-frame tracking with the sparse CNN.

    Parameters
    ----------
    model : o3dtrack.tracking.models.CnnModel, fitted
    camera : Camera
    backend : {'native', 'spconv'}
        The sparse layers that run the network: o3dtrack's own, or spconv's (same weights).
    """

    def __init__(self, model, camera, backend="native"):
        super().__init__(model, camera)
        net = model.net_
        if backend == "spconv":
            from o3dtrack.estimators.cnn.spconv_backend import SpconvArmNet

            net = SpconvArmNet(net).eval()
        elif backend != "native":
            raise ValueError(f"Expected backend 'native' or 'spconv', got {backend!r}")
        self.net, self.coder = net, model.coder_

    def estimate(self, points):
        """A TrackResult from a cloud (robot frame)."""
        import torch

        if len(points) < MIN_ARM_POINTS:
            return TrackResult("no_arm")
        x, headings = self.coder.inputs([points])
        with torch.inference_mode():
            out = self.net(x).numpy()
        return TrackResult.from_angles(self.coder.angles(out, headings)[0], self.arm)


def make_tracker(model, camera, *, cnn_backend="native"):
    """The tracker of a fitted model's kind for one camera."""
    if model.kind == "graph":
        return GraphTracker(model, camera)
    return CnnTracker(model, camera, backend=cnn_backend)


def _nearest_assignment(positions, targets):
    """For each position, a different target index, nearest pairs first."""
    distance = np.linalg.norm(np.asarray(positions)[:, None] - np.asarray(targets)[None], axis=2)
    order = np.full(len(positions), -1)
    for flat in np.argsort(distance, axis=None):
        i, k = np.unravel_index(flat, distance.shape)
        if order[i] < 0 and k not in order:
            order[i] = k
    return order


class FusedTracker:
    """One model tracking the merged cloud of several calibrated cameras.

    Parameters
    ----------
    model : a fitted GraphModel or CnnModel
    cameras : list of o3dtrack.vision.camera.Camera
    """

    def __init__(self, model, cameras, *, cnn_backend="native"):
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


def tracker_for(model, cameras, *, cnn_backend="native"):
    """The tracker of a fitted model on its calibrated cameras: the model's own tracker on one
    camera, a :class:`FusedTracker` on several."""
    cameras = list(cameras)
    if len(cameras) == 1:
        return make_tracker(model, cameras[0], cnn_backend=cnn_backend)
    return FusedTracker(model, cameras, cnn_backend=cnn_backend)
