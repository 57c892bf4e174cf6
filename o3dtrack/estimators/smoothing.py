"""Kalman smoothing of the angle estimates (pykalman), with parameters fitted by EM.

The state is the three angles and their rates (constant-velocity model, one frame interval per
step); the estimates are noisy observations of the angles. EM fits the process and observation
noise on a model's predictions over its training run; the result is stored with the model
(``kalman.json``). Recordings are smoothed offline (forward filter and backward pass); live
streams are filtered online, one update per frame with no look-ahead. Frames without an estimate
(misses) are steps with no observation.

A tracker whose estimates come with a residual (the graph fit's gap to the cloud) says how far
to trust each one. Over the training run, the estimates' squared errors are averaged in bins of
that residual (:meth:`KalmanSmoother.learn_noise`); each frame's observation noise is then the
EM's, scaled by what the training run says of estimates with its residual. A fit that lost the
arm (a link hidden behind another) is trusted as little as such fits were, and the smoother
carries the motion before and after across it, where a fixed noise would follow the fit off.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from o3dtrack.errors import SmootherError, check_fitted


class KalmanSmoother:
    """Constant-velocity Kalman model of the three angles, fitted by EM.

    Parameters
    ----------
    dt : float, seconds
        The frame interval of one step.
    n_iter : int
        EM iterations.

    Attributes
    ----------
    transition_covariance_ : ndarray, shape (6, 6)
    observation_covariance_ : ndarray, shape (3, 3)
        The noise EM fitted, which the online filter uses.
    smooth_covariances_ : (ndarray (6, 6), ndarray (3, 3)) or None
        The noise learned from a training run's truth (:meth:`learn_from_truth`), which the
        offline smoother uses where there is one.
    """

    #: a step longer than this many frame intervals is a gap: the model starts afresh after it
    GAP = 5.0
    #: equal-count bins of the training residuals the observation noise is learned in, and the
    #: fewest estimates per bin (fewer: the noise stays fixed): ten bins of at least 30 estimates
    #: resolve the tail of lost fits, a tenth of the run, and average each bin's errors well
    NOISE_BINS = 10
    NOISE_MIN_PER_BIN = 30

    def __init__(self, *, dt=1 / 6, n_iter=10):
        self.dt = dt
        self.n_iter = n_iter
        self.noise_residuals_ = self.noise_scales_ = None
        self.smooth_covariances_ = None

    def _matrices(self, dt=None):
        F = np.eye(6)
        F[:3, 3:] = (self.dt if dt is None else dt) * np.eye(3)
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        return F, H

    def _step(self, dt, Q=None):
        """Transition matrix and process noise of a step of ``dt`` seconds.

        The noise is fitted for one training frame interval; a longer step (a dropped frame, a
        slower camera) gets proportionally more, so the estimates are trusted more after a gap.
        """
        dt = self.dt if dt is None or not np.isfinite(dt) or dt <= 0 else float(dt)
        Q = self.transition_covariance_ if Q is None else Q
        return self._matrices(dt)[0], Q * (dt / self.dt)

    def _filter(self, first, timestamps=None, scales=None):
        """pykalman's filter of the offline smoother: the noise learned from the truth where
        there is one, else EM's."""
        from pykalman import KalmanFilter

        check_fitted(self, "observation_covariance_", how="fit() or from_dict()")
        Q, R = self.smooth_covariances_ or (self.transition_covariance_,
                                            self.observation_covariance_)
        F, H = self._matrices()
        if timestamps is not None and len(timestamps) > 1:
            steps = [self._step(dt, Q) for dt in np.diff(np.asarray(timestamps, dtype=float))]
            F, Q = np.array([f for f, _ in steps]), np.array([q for _, q in steps])
        R = R if scales is None else _scaled(R, scales)
        return KalmanFilter(transition_matrices=F, observation_matrices=H, n_dim_state=6,
                            n_dim_obs=3, transition_covariance=Q, observation_covariance=R,
                            initial_state_mean=np.concatenate([first, np.zeros(3)]),
                            initial_state_covariance=np.diag([1e-2] * 3 + [1.0] * 3))

    def fit(self, angles):
        """Fit the noise covariances by EM on a run of estimates (n, 3), radians, NaN for misses."""
        from pykalman import KalmanFilter

        obs = _masked(angles)
        if obs.count(axis=0).min() < 10:
            raise SmootherError("need at least 10 estimates to fit the smoother")
        F, H = self._matrices()
        first = np.ma.median(obs, axis=0).filled(0.0)
        kf = KalmanFilter(transition_matrices=F, observation_matrices=H,
                          transition_covariance=np.diag([1e-6] * 3 + [1e-4] * 3),
                          observation_covariance=1e-4 * np.eye(3),
                          initial_state_mean=np.concatenate([first, np.zeros(3)]),
                          initial_state_covariance=np.diag([1e-2] * 3 + [1.0] * 3),
                          em_vars=["transition_covariance", "observation_covariance"])
        kf = kf.em(obs, n_iter=self.n_iter)
        self.transition_covariance_ = np.asarray(kf.transition_covariance)
        self.observation_covariance_ = np.asarray(kf.observation_covariance)
        return self

    def learn_noise(self, predicted, truth, residuals):
        """Learn how the estimates' errors grow with their residual, from a training run.

        The estimates are put in ``NOISE_BINS`` bins of equal count by residual. In each bin,
        the mean squared error per angle is taken at the bin's median residual; a larger
        residual is never trusted more (the means are made non-decreasing). The scales are those
        means over the run's median estimate's, so the EM's noise stays that of a typical frame.
        With too few estimates the noise stays fixed.

        Parameters
        ----------
        predicted, truth : ndarray, shape (n, 3), radians, NaN where none
        residuals : ndarray, shape (n,), NaN where none
        """
        predicted, truth = np.asarray(predicted, float), np.asarray(truth, float)
        residuals = np.asarray(residuals, float)
        use = np.isfinite(predicted).all(axis=1) & np.isfinite(truth).all(axis=1) & \
            np.isfinite(residuals)
        self.noise_residuals_ = self.noise_scales_ = None
        if use.sum() < self.NOISE_BINS * self.NOISE_MIN_PER_BIN:
            return self
        r, squared = residuals[use], (predicted[use] - truth[use]) ** 2
        order = np.argsort(r, kind="stable")
        bins = np.array_split(order, self.NOISE_BINS)
        levels = np.array([np.median(r[b]) for b in bins])
        means = np.maximum.accumulate(np.array([squared[b].mean(axis=0) for b in bins]), axis=0)
        typical = _interpolated(np.median(r, keepdims=True), levels, means)[0]
        if not (typical > 0).all():
            return self
        self.noise_residuals_, self.noise_scales_ = levels, means / typical
        return self

    def learn_from_truth(self, predicted, truth, residuals=None, *, em_frames=None):
        """Learn the offline smoother's noise from a training run's truth (the robot's log).

        EM sees only the estimates, and cannot tell an error that lasts a few frames (the fit's
        error follows the pose) from motion: it takes part of the error for the arm moving, and
        smooths too little. Here the process noise is EM's over the true angles themselves (how
        the arm moved), and the observation noise the covariance of the estimates' errors, each
        error over the square root of its noise scale (:meth:`noise_scale`), so that a typical
        frame's noise is a typical error. Fewer than ``NOISE_BINS * NOISE_MIN_PER_BIN`` frames with
        both learn nothing. The online filter keeps EM's noise: smoothing that much without
        the frames to come would only lag.

        Parameters
        ----------
        predicted, truth : ndarray, shape (n, 3), radians, NaN where none (consecutive frames)
        residuals : ndarray, shape (n,), NaN where none, optional
        em_frames : int, optional
            The EM over the true angles runs on this many first frames (its cost grows with
            them); the errors are taken over all.
        """
        from pykalman import KalmanFilter

        predicted, truth = np.asarray(predicted, float), np.asarray(truth, float)
        self.smooth_covariances_ = None
        both = np.isfinite(predicted).all(axis=1) & np.isfinite(truth).all(axis=1)
        if both.sum() < self.NOISE_BINS * self.NOISE_MIN_PER_BIN:
            return self
        error = predicted[both] - truth[both]
        if residuals is not None:
            error = error / np.sqrt(self.noise_scale(np.asarray(residuals, float)[both]))
        R = np.cov(error.T)
        F, H = self._matrices()
        # the log's angles are exact: a tiny observation noise, only so the filter stays solvable
        kf = KalmanFilter(transition_matrices=F, observation_matrices=H,
                          transition_covariance=self.transition_covariance_,
                          observation_covariance=1e-10 * np.eye(3),
                          initial_state_mean=np.concatenate([_first(_masked(truth)), np.zeros(3)]),
                          initial_state_covariance=np.diag([1e-4] * 3 + [1e-2] * 3),
                          em_vars=["transition_covariance"])
        Q = np.asarray(kf.em(_masked(truth[:em_frames]), n_iter=self.n_iter).transition_covariance)
        if np.isfinite(Q).all() and np.isfinite(R).all() and (np.linalg.eigvalsh(R) > 0).all():
            self.smooth_covariances_ = (Q, R)
        return self

    def noise_scale(self, residuals):
        """Each estimate's observation-noise scale per angle (n, 3) from its residual (n,):
        one where the smoother learned none, or where the residual is unknown (NaN)."""
        residuals = np.asarray(residuals, float).reshape(-1)
        if self.noise_scales_ is None:
            return np.ones((len(residuals), 3))
        known = np.isfinite(residuals)
        out = np.ones((len(residuals), 3))
        out[known] = _interpolated(residuals[known], self.noise_residuals_, self.noise_scales_)
        return out

    def smooth(self, angles, timestamps=None, residuals=None):
        """Offline: smoothed angles (n, 3) of a whole run of estimates (n, 3), NaN for misses.

        ``timestamps`` (n,) seconds: the frame times; by default one ``dt`` apart. A gap of more
        than ``GAP`` frame intervals starts a new stretch (the rates before it say nothing about
        the state after it), smoothed on its own. ``residuals`` (n,): each estimate's residual,
        which scales its noise where the smoother learned how (:meth:`learn_noise`).
        """
        obs = _masked(angles)
        scales = None if residuals is None or self.noise_scales_ is None else \
            self.noise_scale(residuals)
        out = np.full(obs.shape, np.nan)
        if timestamps is None:
            bounds = [0, len(obs)]
        else:
            stamps = np.asarray(timestamps, dtype=float)
            cut = np.flatnonzero(np.diff(stamps) > self.GAP * self.dt) + 1
            bounds = [0, *cut.tolist(), len(obs)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            part = obs[a:b]
            if part.count() == 0:
                continue
            if b - a < 3:  # a stretch of one or two frames: nothing to smooth
                out[a:b] = part.filled(np.nan)
                continue
            times = None if timestamps is None else stamps[a:b]
            means, _ = self._filter(_first(part), times,
                                    None if scales is None else scales[a:b]).smooth(part)
            out[a:b] = means[:, :3]
        return out

    def filter(self, angles, timestamps=None, residuals=None):
        """Causal: the online filter's output for each frame of a run (n, 3)."""
        return self.filter_echoed(angles, None, timestamps, residuals)[0]

    def filter_echoed(self, angles, reference, timestamps=None, residuals=None):
        """The online filter's output for each frame of a run (n, 3), and ``reference`` (n, 3),
        another signal of the same frames (None: none), put through the same steps
        (:meth:`FilterStep.echo`; NaN where the filter has no output or the reference none)."""
        online = self.online()
        n = len(angles)
        stamps = [None] * n if timestamps is None else timestamps
        residuals = [None] * n if residuals is None else residuals
        references = [None] * n if reference is None else np.asarray(reference, dtype=float)
        out, echoed, state = np.full((n, 3), np.nan), np.full((n, 3), np.nan), None
        for k, (a, t, r) in enumerate(zip(np.asarray(angles, dtype=float), stamps, residuals)):
            out[k] = online.update(a, t, r)
            if reference is not None:
                state = online.step.echo(state, references[k])
                if state is not None:
                    echoed[k] = state[:3]
        return out, (None if reference is None else echoed)

    def online(self):
        """An :class:`OnlineFilter` that takes one estimate per frame."""
        return OnlineFilter(self)

    def to_dict(self):
        out = {"kind": "kalman_constant_velocity", "dt_s": self.dt, "n_iter": self.n_iter,
               "transition_covariance": self.transition_covariance_.tolist(),
               "observation_covariance": self.observation_covariance_.tolist()}
        if self.noise_scales_ is not None:
            out["noise_by_residual"] = {"residual": self.noise_residuals_.tolist(),
                                        "scale": self.noise_scales_.tolist()}
        if self.smooth_covariances_ is not None:
            Q, R = self.smooth_covariances_
            out["smoothing_noise_from_truth"] = {"transition_covariance": Q.tolist(),
                                                 "observation_covariance": R.tolist()}
        return out

    @classmethod
    def from_dict(cls, data):
        try:
            model = cls(dt=float(data["dt_s"]), n_iter=int(data["n_iter"]))
            model.transition_covariance_ = np.asarray(data["transition_covariance"], dtype=float)
            model.observation_covariance_ = np.asarray(data["observation_covariance"], dtype=float)
            noise = data.get("noise_by_residual")  # a file without it learned no residual noise
            if noise is not None:
                model.noise_residuals_ = np.asarray(noise["residual"], dtype=float)
                model.noise_scales_ = np.asarray(noise["scale"], dtype=float)
            truth = data.get("smoothing_noise_from_truth")  # a file without it learned none from truth
            if truth is not None:
                model.smooth_covariances_ = (
                    np.asarray(truth["transition_covariance"], dtype=float),
                    np.asarray(truth["observation_covariance"], dtype=float))
        except (KeyError, TypeError, ValueError) as exc:
            raise SmootherError(f"malformed smoother parameters ({exc})") from None
        shapes = [(model.transition_covariance_, model.observation_covariance_)]
        if model.smooth_covariances_ is not None:
            shapes.append(model.smooth_covariances_)
        if any(Q.shape != (6, 6) or R.shape != (3, 3) for Q, R in shapes):
            raise SmootherError("malformed smoother parameters (covariance shapes)")
        if model.noise_scales_ is not None and (
                model.noise_residuals_.ndim != 1
                or model.noise_scales_.shape != (len(model.noise_residuals_), 3)
                or not (model.noise_scales_ > 0).all()
                or (np.diff(model.noise_residuals_) < 0).any()):
            raise SmootherError("malformed smoother parameters (noise by residual)")
        return model

    def save(self, path):
        with open(path, "w") as f:
            json.dump(self.to_dict(), f, indent=2)

    @classmethod
    def load(cls, path):
        try:
            with open(path) as f:
                return cls.from_dict(json.load(f))
        except (OSError, ValueError) as exc:
            raise SmootherError(f"{path}: cannot read smoother ({exc})") from None


@dataclass(frozen=True)
class FilterStep:
    """What one :meth:`OnlineFilter.update` did, to be done to another signal (:meth:`echo`).

    The filter is linear in its estimates: its gains follow from the frame times and the
    residuals alone. So a second signal put through the same transitions and gains comes out
    with the same lag where the motion starts, stops or turns, and the difference of the two
    outputs is the filter's output for the difference of its inputs. The monitor compares the
    filtered estimate with the robot's reported state put through it so: what remains is what
    the cameras saw differ from what the robot reported, not the filter lagging the motion.
    """

    #: The filter's state (6,) after the step: angles and rates; None where it has no output
    #: (no estimate yet).
    mean: np.ndarray | None
    #: The transition (6, 6) of the step; None where the filter started afresh at this frame.
    F: np.ndarray | None = None
    #: The gain (6, 3) of its update; None where the frame had no estimate (a prediction only).
    K: np.ndarray | None = None

    def echo(self, state, reference):
        """Another signal's state (6,) after this step: ``state`` its state before (None: none
        yet), ``reference`` its value at this frame (3,). None where the filter has no output,
        or the step takes an update and the reference is missing. A signal with no state yet
        starts at its reference with the filter's rates, as the filter starts at its estimate
        (with rates of zero, when it starts afresh)."""
        have = reference is not None and np.isfinite(reference).all()
        if self.mean is None or (self.K is not None and not have):
            return None
        if state is None or self.F is None:
            return np.concatenate([reference, self.mean[3:]]) if have else None
        state = self.F @ state
        if self.K is not None:
            state = state + self.K @ (np.asarray(reference, float) - state[:3])
        return state


class OnlineFilter:
    """One Kalman update per frame; ``update(None)`` or NaN angles for a frame without estimate.

    The same model as the offline smoother, written out in numpy (a predict and an update step)
    so that a frame costs microseconds, not pykalman's per-call overhead. ``step`` is the last
    update's :class:`FilterStep`.
    """

    def __init__(self, smoother):
        check_fitted(smoother, "observation_covariance_", how="fit() or from_dict()")
        self.smoother = smoother
        self._H = smoother._matrices()[1]
        self._R = smoother.observation_covariance_
        self._mean = self._cov = self._time = None
        self.step = FilterStep(None)

    def update(self, angles, timestamp=None, residual=None):
        """Filtered angles (3,) after this frame's estimate (3,) radians, or NaN before the first.

        ``timestamp`` (seconds): the frame's time; by default one ``dt`` after the last.
        ``residual``: the estimate's, which scales its noise (:meth:`KalmanSmoother.learn_noise`).
        """
        dt = None
        if timestamp is not None:
            dt = None if self._time is None else timestamp - self._time
            self._time = timestamp
        angles = None if angles is None else np.asarray(angles, dtype=float)
        missing = angles is None or not np.isfinite(angles).all()
        if dt is not None and dt > self.smoother.GAP * self.smoother.dt:
            self._mean = None  # a gap: start afresh at the next estimate
        if self._mean is None:
            if missing:
                self.step = FilterStep(None)
                return np.full(3, np.nan)
            self._mean = np.concatenate([angles, np.zeros(3)])
            self._cov = np.diag([1e-2] * 3 + [1.0] * 3)
            K = self._update(angles, residual)
            self.step = FilterStep(self._mean.copy(), None, K)
            return self._mean[:3].copy()
        F, Q = self.smoother._step(dt)
        self._mean = F @ self._mean
        self._cov = F @ self._cov @ F.T + Q
        K = None if missing else self._update(angles, residual)
        self.step = FilterStep(self._mean.copy(), F, K)
        return self._mean[:3].copy()

    def _update(self, angles, residual):
        """The update by one estimate; returns its gain."""
        H, R = self._H, self._R
        if residual is not None and self.smoother.noise_scales_ is not None:
            R = _scaled(R, self.smoother.noise_scale([residual]))[0]
        S = H @ self._cov @ H.T + R
        K = np.linalg.solve(S, H @ self._cov).T
        self._mean = self._mean + K @ (angles - H @ self._mean)
        # Joseph's form keeps the covariance symmetric and positive definite over any number of
        # frames; the short form P - K H P loses that to rounding within a few thousand frames at
        # 90 FPS, until S cannot be solved
        A = np.eye(len(self._mean)) - K @ H
        self._cov = A @ self._cov @ A.T + K @ R @ K.T
        return K


def _interpolated(x, levels, values):
    """``values`` (m, 3) given at ``levels`` (m,), linearly interpolated at ``x`` (n,) per
    column, held at the ends."""
    return np.stack([np.interp(x, levels, values[:, k]) for k in range(values.shape[1])], axis=1)


def _scaled(R, scales):
    """Observation covariances (n, 3, 3): ``R`` with each angle's variance times its scale
    (n, 3), the correlations kept."""
    root = np.sqrt(np.asarray(scales, float))
    return R[None] * root[:, :, None] * root[:, None, :]


def _masked(angles):
    angles = np.asarray(angles, dtype=float)
    if angles.ndim != 2 or angles.shape[1] != 3:
        raise ValueError(f"Expected angles of shape (n, 3), got {angles.shape}")
    return np.ma.masked_invalid(angles)


def _first(obs):
    first = np.flatnonzero(~np.ma.getmaskarray(obs).any(axis=1))
    return obs[first[0]].filled(0.0) if len(first) else np.zeros(3)
