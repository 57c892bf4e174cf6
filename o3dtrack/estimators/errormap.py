"""How large a fit's error is at each pose, learned from a run whose true angles are known.

A fit's error depends on the pose: a camera the arm points at sees it end-on and reads it
poorly, a link hidden behind another leaves its angle to the rest. Where several fits of one
moment are combined (``o3dtrack.estimators.combine.combine_estimates``), each should count by how good it
is at that pose, not on average. :class:`ErrorMap` gives each angle's mean absolute error at a
pose as a Gaussian-kernel average of the errors at the training poses. The kernel's width is
the one, of a wide range, under which the errors of each part of the run are best predicted
from the others (the Laplace likelihood of held-out contiguous folds), so the data says how far
an error carries over the pose space.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o3dtrack.errors import ModelError

#: kernel widths tried, radians: from a few degrees to beyond the joints' ranges, where the map
#: becomes one mean error; the held-out likelihood picks among them
BANDWIDTHS = np.radians(2.0 * 2.0 ** np.arange(7))

#: weights, in frames, of the run's overall error added to the kernel's average: a pose with
#: few training poses near it gets about the overall error, not the errors of those few; the
#: held-out likelihood picks among them with the width
PRIOR_FRAMES = (1.0, 4.0, 16.0, 64.0)

#: contiguous parts of the run each held out in turn to pick the width
FOLDS = 5

#: training poses kept: enough to cover a run's pose space, few enough for a lookup per frame
MAX_POSES = 1500

#: a Gaussian error's standard deviation over its mean absolute value, sqrt(pi / 2)
SIGMA_PER_MEAN_ABS = float(np.sqrt(np.pi / 2))


class ErrorMap:
    """Each angle's mean absolute error as a function of the pose.

    Parameters
    ----------
    poses : ndarray, shape (n, 3), radians
        Training poses (the true angles).
    errors : ndarray, shape (n, 3), radians
        The fit's absolute error per angle at each pose.
    bandwidth : float, radians
        The Gaussian kernel's width over the angles.
    prior_frames : float
        The weight of the run's overall error in each average, in frames.
    """

    def __init__(self, poses, errors, bandwidth, prior_frames=1.0):
        self.poses = np.asarray(poses, float)
        self.errors = np.abs(np.asarray(errors, float))
        self.bandwidth, self.prior_frames = float(bandwidth), float(prior_frames)
        if self.poses.ndim != 2 or self.poses.shape[1] != 3 or self.errors.shape != self.poses.shape:
            raise ValueError(f"expected poses and errors of shape (n, 3), got {self.poses.shape} "
                             f"and {self.errors.shape}")
        self.overall = self.errors.mean(axis=0)

    @classmethod
    def fit(cls, poses, errors):
        """The map of a run's errors (``errors``: fit minus truth, radians, NaN where no fit),
        its kernel width picked from ``BANDWIDTHS``; None with fewer frames than two per fold."""
        poses, errors = np.asarray(poses, float), np.asarray(errors, float)
        use = np.isfinite(poses).all(axis=1) & np.isfinite(errors).all(axis=1)
        if use.sum() < 2 * FOLDS:
            return None
        poses, errors = poses[use], np.abs(errors[use])
        step = int(np.ceil(len(poses) / MAX_POSES))
        poses, errors = poses[::step], errors[::step]
        fold = np.arange(len(poses)) * FOLDS // len(poses)

        def held_out_cost(choice):
            cost = 0.0
            for k in range(FOLDS):
                rest = cls(poses[fold != k], errors[fold != k], *choice)
                scale = rest.mean_abs(poses[fold == k])
                cost += float((np.log(scale) + errors[fold == k] / scale).sum())
            return cost

        best = min(((h, w) for h in BANDWIDTHS for w in PRIOR_FRAMES), key=held_out_cost)
        return cls(poses, errors, *best)

    def mean_abs(self, poses):
        """Each angle's expected absolute error, radians, at ``poses`` (3,) or (m, 3). The run's
        overall error is added to the kernel's average as ``prior_frames`` frames, so that a pose
        far from every training pose gets the overall error and none gets 0."""
        poses = np.asarray(poses, float)
        one = poses.ndim == 1
        poses = np.atleast_2d(poses)
        out = np.empty((len(poses), 3))
        for start in range(0, len(poses), 256):
            block = poses[start:start + 256]
            d2 = ((block[:, None, :] - self.poses[None]) ** 2).sum(axis=2)
            weight = np.exp(-0.5 * d2 / self.bandwidth ** 2)
            out[start:start + 256] = (weight @ self.errors + self.prior_frames * self.overall) / \
                (weight.sum(axis=1)[:, None] + self.prior_frames)
        return out[0] if one else out

    def spread(self, pose):
        """The typical error per angle (3,), radians, at ``pose`` (3,): as a standard deviation,
        to compare with ``GraphModel.spread``."""
        return SIGMA_PER_MEAN_ABS * self.mean_abs(pose)

    def describe(self):
        """One line: the range of the spread over the training poses per angle, and the width."""
        spread = np.degrees(SIGMA_PER_MEAN_ABS * self.mean_abs(self.poses))
        low, high = np.percentile(spread, [5, 95], axis=0)
        ranges = ", ".join(f"{a:.2f}-{b:.2f}" for a, b in zip(low, high))
        return (f"its error by pose: spread {ranges} deg per angle over the training poses "
                f"(5th-95th percentile; kernel {np.degrees(self.bandwidth):.0f} deg)")

    def save(self, path):
        np.savez(Path(path), poses=self.poses.astype(np.float32),
                 errors=self.errors.astype(np.float32), bandwidth=self.bandwidth,
                 prior_frames=self.prior_frames)

    @classmethod
    def load(cls, path):

        try:
            with np.load(Path(path)) as data:
                return cls(data["poses"], data["errors"], float(data["bandwidth"]),
                           float(data["prior_frames"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ModelError(f"{path}: unreadable error map ({exc})") from None
