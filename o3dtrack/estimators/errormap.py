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

    def spread_range(self, factor=1.0):
        """The 5th to 95th percentile of the spread (``factor`` x it) over the training poses
        per angle, degrees, as text."""
        spread = np.degrees(SIGMA_PER_MEAN_ABS * factor * self.mean_abs(self.poses))
        low, high = np.percentile(spread, [5, 95], axis=0)
        return ", ".join(f"{a:.2f}-{b:.2f}" for a, b in zip(low, high))

    def describe(self):
        """One line: the range of the spread over the training poses per angle, and the width."""
        return (f"its error by pose: spread {self.spread_range()} deg per angle over the training "
                f"poses (5th-95th percentile; kernel {np.degrees(self.bandwidth):.0f} deg)")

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


#: exponents tried for how a fit's error grows with its residual beyond the typical residual;
#: the held-out likelihood picks one (0: the residual tells nothing)
RESIDUAL_POWERS = (0.0, 0.5, 1.0, 1.5, 2.0)

#: shares of fits lost to something the pose does not explain (a wrong local minimum, a cloud
#: cut short) tried for the outlier part of the error's distribution
OUTLIER_SHARES = (0.0, 1e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1)

#: an error beyond this many times its angle's median error is an outlier's, and is cut to it
#: before the scale by pose is learned
OUTLIER_MEDIANS = 10.0


class ErrorScale:
    """How far off a fit may be at a pose and a residual, learned from fits held out of what
    they were corrected by: each angle's error as a Laplace distribution whose scale is the
    error map's mean absolute error at the pose, times ``(residual / typical) ** power`` where
    the residual is above the typical one, mixed with a small share of fits that are off
    anywhere in the joint's range (:meth:`log_density`).

    Parameters
    ----------
    error_map : ErrorMap
        Of the held-out errors.
    power : float
        How the scale grows with the fit's residual beyond ``typical_residual``.
    typical_residual : float or None, metres
        The median residual of the held-out fits (None: fits without a residual, a CNN's).
    outlier_share : float
    ranges : ndarray, shape (3,), radians
        The joints' ranges, over which an outlier is spread evenly.
    """

    def __init__(self, error_map, power, typical_residual, outlier_share, ranges, mean_factor=1.0):
        self.error_map, self.power = error_map, float(power)
        self.mean_factor = float(mean_factor)
        self.typical_residual = None if typical_residual is None else float(typical_residual)
        self.outlier_share = float(outlier_share)
        self.ranges = np.asarray(ranges, float)

    @classmethod
    def fit(cls, poses, errors, residuals=None, *, ranges):
        """The scale of held-out fits' ``errors`` (fit minus truth, radians, NaN where none) at
        their true ``poses``; ``residuals`` (metres, NaN where none) where the fits have them.
        None with too few fits (:meth:`ErrorMap.fit`)."""
        poses, errors = np.asarray(poses, float), np.asarray(errors, float)
        use = np.isfinite(poses).all(axis=1) & np.isfinite(errors).all(axis=1)
        residuals = None if residuals is None else np.asarray(residuals, float)
        if residuals is not None and not np.any(np.isfinite(residuals) & (residuals > 0)):
            residuals = None  # fits without a residual (a CNN's)
        if residuals is not None:
            use &= np.isfinite(residuals) & (residuals > 0)
        if use.sum() < 2 * FOLDS:
            return None
        poses, errors = poses[use], np.abs(errors[use])
        # a lost fit's error belongs to the outliers, not to its pose's scale
        clipped = np.minimum(errors, OUTLIER_MEDIANS * np.median(errors, axis=0))
        error_map = ErrorMap.fit(poses, clipped)
        if error_map is None:
            return None
        base = np.maximum(error_map.mean_abs(poses), 1e-9)
        ranges = np.asarray(ranges, float)
        typical, ratio = None, np.ones((len(poses), 1))
        if residuals is not None:
            typical = float(np.median(residuals[use]))
            ratio = np.maximum(residuals[use] / typical, 1.0)[:, None]
        powers = RESIDUAL_POWERS if residuals is not None else (0.0,)

        def cost(choice):
            power, share = choice
            # the map's average already holds the run's mean inflation: divided out
            scale = base * ratio ** power / np.mean(ratio ** power)
            return -_mixture_log_density(errors, scale, share, ranges).sum()

        power, share = min(((p, s) for p in powers for s in OUTLIER_SHARES), key=cost)
        return cls(error_map, power, typical, share, ranges, np.mean(ratio ** power))

    def scale(self, pose, residual=None):
        """Each angle's Laplace scale (3,), radians, at ``pose`` (3,) for a fit of ``residual``
        (metres; None: the typical residual's)."""
        base = self.error_map.mean_abs(pose) / self.mean_factor
        if residual is not None and self.typical_residual and np.isfinite(residual):
            base = base * max(float(residual) / self.typical_residual, 1.0) ** self.power
        return base

    def log_density(self, errors, scale):
        """The log density of ``errors`` (3, ...), radians, one row per angle, under the
        angles' scales ``scale``: (3,), or shaped to broadcast with ``errors``."""
        errors, scale = np.asarray(errors, float), np.asarray(scale, float)
        shape = (3,) + (1,) * (errors.ndim - 1)
        if scale.ndim == 1:
            scale = scale.reshape(shape)
        return _mixture_log_density(np.abs(errors), scale, self.outlier_share,
                                    self.ranges.reshape(shape))

    def describe(self):
        told = (f"its error by pose: spread {self.error_map.spread_range(1 / self.mean_factor)} "
                f"deg per angle at a typical residual (5th-95th percentile); outliers "
                f"{100 * self.outlier_share:g}%")
        if self.typical_residual:
            told += (f"; scale x (residual / {1000 * self.typical_residual:.2f} mm) ^ "
                     f"{self.power:g} beyond it")
        return told

    def save(self, path):
        np.savez(Path(path), poses=self.error_map.poses.astype(np.float32),
                 errors=self.error_map.errors.astype(np.float32),
                 bandwidth=self.error_map.bandwidth, prior_frames=self.error_map.prior_frames,
                 power=self.power, typical_residual=np.nan if self.typical_residual is None
                 else self.typical_residual, outlier_share=self.outlier_share, ranges=self.ranges,
                 mean_factor=self.mean_factor)

    @classmethod
    def load(cls, path):
        try:
            with np.load(Path(path)) as data:
                error_map = ErrorMap(data["poses"], data["errors"], float(data["bandwidth"]),
                                     float(data["prior_frames"]))
                typical = float(data["typical_residual"])
                return cls(error_map, float(data["power"]), typical if np.isfinite(typical)
                           else None, float(data["outlier_share"]), data["ranges"],
                           float(data["mean_factor"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ModelError(f"{path}: unreadable error scale ({exc})") from None


def _mixture_log_density(abs_errors, scale, share, ranges):
    laplace = -abs_errors / scale - np.log(2 * scale)
    if share <= 0:
        return laplace
    return np.logaddexp(np.log1p(-share) + laplace, np.log(share / ranges))
