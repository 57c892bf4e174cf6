"""The safety monitor: the tracker's estimate against the state the robot reports.

The robot's state comes from its log (a robot_state.csv on the frames' clock) or from its serial
port, polled beside the tracker (the state at a frame is then the log interpolated to the host
time the frame arrived, the clock ``record`` times frames on). Each frame gets the reported
angles, the divergence of the estimate from them (the largest joint difference, degrees, and the
tool's distance, mm) and a status:

- ``diverged``: the cameras and the robot disagree (the estimate is kept in its columns). One
  event starts each episode and a ``recovered`` event ends it. What counts as disagreeing is
  the monitor's rule: by default a sequential test (:class:`SequentialTest`), which weighs
  each frame's difference against the error the model makes at that pose and fit residual on
  frames it was not fitted on, and adds up the evidence of a slipped joint frame by frame
  until it is beyond doubt; or fixed thresholds (:class:`Thresholds`), above which the
  difference must stay for ``confirm_s``. Either judges each frame's own estimate, before the
  Kalman filter, against the robot's state at the frame: the filter's lag is no evidence.
- ``blind``: no estimate for ``blind_s`` in a row. A single miss is not an alarm.
- ``occluded``: the estimate does not explain its cloud (a quarter more of its points lie off
  the posed arm than is typical of the run, or its fit residual is over twice the run's
  typical): something other than the arm is in the arm's zone, such as a hand. The frame is a
  miss (for the Kalman filter too) and counts towards ``blind``.
- ``robot_silent``: the robot's log has no state near the frame.

The divergence columns are those of the output's angles: where they are the online Kalman
filter's, the robot's state they are compared with is put through the same filter steps
(:class:`o3dtrack.estimators.smoothing.FilterStep`), since the filter lags the arm where it
starts, stops or turns.

The rule comes from the model (:func:`alarm_rule`): the sequential test where the model learned
its held-out errors (``error_scale_``), else thresholds at a multiple of its measured mean
error or of the divergence its estimate kept under over its training run.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np

from o3dtrack.errors import MonitorError
from o3dtrack.estimators.graphfit import unexplained
from o3dtrack.io.recording import read_robot_log
from o3dtrack.io.result import TrackResult
from o3dtrack.io.uarm import StateLogger, UArm

#: The columns a monitor run adds to the output CSV, and those ``track --robot`` adds.
ROBOT_COLUMNS = ("robot_alpha0_deg", "robot_alpha1_deg", "robot_alpha2_deg")
MONITOR_COLUMNS = ROBOT_COLUMNS + ("divergence_deg", "divergence_mm")

#: The smallest slip in a joint the sequential test looks for, degrees: the size of a lost
#: step or a slipped belt worth an alarm.
FAULT_DEG = 2.0
#: The evidence (natural log of the likelihood ratio of a slip against none) at which the
#: sequential test alarms: chosen on the curve of false alarms against detection delay that
#: ``o3dtrack bench alarms`` measures, on seeds kept apart from those it reports.
ALARM_NATS = 40.0
#: A single frame gives at most this share of the evidence for an alarm: one fit lost alone
#: is not a fault.
FRAME_SHARE = 0.5
#: The sequential test weighs the frames of the last this many seconds (at least the first
#: and at most the second of ``EVIDENCE_FRAMES`` of them): a small slip at a pose the model
#: reads poorly adds up over them, and a fault that ended leaves them.
EVIDENCE_S, EVIDENCE_FRAMES = 3.0, (8, 90)
#: The least scale of a frame's error, radians: a pose the model never erred at still gets one.
LEAST_SCALE = np.radians(0.02)
#: The default threshold as a multiple of the model's measured mean angle error. A frame's
#: largest joint error is a few times the mean (the largest of three, and its tail), and a new
#: run is less accurate than the run the error was measured on.
FACTOR = 5.0
#: The percentile of a training run's divergence (:func:`divergence_tail`) the thresholds from
#: the tail are a multiple of: set by the run's harder poses, not by its single worst moment.
TAIL_PERCENTILE = 99.0
#: The default thresholds from the tail as a multiple of it: a run being watched holds rarer
#: poses than its share of the training run's frames beyond the percentile, and its estimate
#: was not fitted on it.
TAIL_FACTOR = 1.5
#: Fewer frames than this with an estimate and a true state tell no tail: the percentile
#: would be the largest divergence of the run.
TAIL_MIN_FRAMES = 100
#: What the thresholds may be a multiple of (:meth:`Thresholds.for_model`).
MEASURES = ("auto", "sequential", "error", "tail")
#: A fit whose residual is this many times the run's typical (median) residual does not explain
#: its cloud; normal fits stay within about 1.5 times it.
OCCLUDED_FACTOR = 2.0
#: An estimate that leaves this share of its cloud more unexplained than the run's typical
#: estimate does (``o3dtrack.estimators.graphfit.unexplained``) has something other than the arm in its
#: cloud.
OCCLUDED_SHARE = 0.25
#: A robot state older than this many of its log's intervals is not judged against.
STALE = 2.5
#: Trusted residuals the typical residual is the median of.
RESIDUAL_WINDOW = 200


# ---------------------------------------------------------------------------- the robot's state
class RobotLog:
    """A recorded robot log: the state at a time is its linear interpolation.

    Parameters
    ----------
    times : ndarray, shape (n,), seconds, increasing
    angles_deg : ndarray, shape (n, 3)
    silent_s : float, optional
        A time longer than this after the log's last sample before it has no state. Default:
        five of the log's median intervals, at least 0.5 s.
    """

    def __init__(self, times, angles_deg, *, silent_s=None, name="robot log"):
        self.times = np.asarray(times, float)
        self.angles = np.asarray(angles_deg, float).reshape(-1, 3)
        if len(self.times) < 2:
            raise MonitorError(f"{name}: needs at least two states")
        self.interval = float(np.median(np.diff(self.times)))
        self.silent_s = default_silence(self.interval) if silent_s is None else float(silent_s)
        self.name = name

    @classmethod
    def from_csv(cls, path, **kwargs):
        """A recording's robot_state.csv."""
        return cls(*read_robot_log(path), name=str(path), **kwargs)

    def at(self, timestamp, arrived=None):
        """The state (3,), degrees, at a frame time and its age (seconds since the log's last
        sample before the time); None for the state where the log is silent: more than
        ``silent_s`` after that sample, as a live log would be. Across a gap the last state
        holds, not the interpolation."""
        t = float(timestamp)
        if not np.isfinite(t) or t < self.times[0] - self.silent_s:
            return None, np.inf
        k = int(np.searchsorted(self.times, t, side="right")) - 1
        if k < 0:
            return self.angles[0].copy(), 0.0
        age = t - self.times[k]
        if age > self.silent_s:
            return None, age
        if k == len(self.times) - 1 or self.times[k + 1] - self.times[k] > self.silent_s:
            return self.angles[k].copy(), age
        return _interpolate(t, self.times, self.angles), 0.0


def _interpolate(t, times, angles):
    """The log's states (n, 3) linearly interpolated to time ``t``."""
    return np.array([np.interp(t, times, angles[:, j]) for j in range(3)])


def default_silence(interval):
    """How long without a state counts as silence, from the log's own interval."""
    return max(0.5, 5.0 * float(interval))


class LiveRobot:
    """A robot polled over its serial port beside the tracker (``StateLogger``).

    The state at a frame is the log interpolated to the host time the frame arrived (the
    latest sample when the frame is newer than it), or None when the latest sample is older
    than ``silent_s``.

    Parameters
    ----------
    robot : o3dtrack.io.uarm.UArm
    rate_hz : float
    """

    def __init__(self, robot, *, rate_hz=25.0, silent_s=None, clock=time.monotonic):

        self.robot, self.clock, self.name = robot, clock, robot.name
        self.interval = 1.0 / rate_hz
        self.silent_s = default_silence(self.interval) if silent_s is None else float(silent_s)
        self._samples = collections.deque(maxlen=max(8, int(4 * rate_hz)))
        self._lock = threading.Lock()
        self.logger = StateLogger(robot, self._keep, rate_hz=rate_hz).start()
        # the first frame should find a state: a robot that cannot give one fails here, in one line
        if not self.logger.wait_for(lambda sample: True, robot.timeout + 1.0):
            self.logger.stop()
            raise MonitorError(f"{robot.name}: no state from the robot")

    def _keep(self, sample):
        with self._lock:
            self._samples.append(sample)

    @property
    def error(self):
        return self.logger.error

    def at(self, timestamp, arrived=None):
        """The state at the host time a frame arrived, and its age (see RobotLog.at)."""
        t = self.clock() if arrived is None else float(arrived)
        with self._lock:
            samples = list(self._samples)
        if not samples or t - samples[-1].time > self.silent_s:
            return None, np.inf if not samples else t - samples[-1].time
        times = np.array([s.time for s in samples])
        angles = np.array([s.angles_deg for s in samples])
        if t >= times[-1]:
            return angles[-1].copy(), t - times[-1]
        return _interpolate(t, times, angles), 0.0

    def close(self):
        self.logger.stop()


# ---------------------------------------------------------------------------- the thresholds
@dataclass(frozen=True)
class Thresholds:
    """When the estimate and the robot disagree.

    Attributes
    ----------
    deg : float
        Largest joint difference (degrees) above which a frame diverges.
    mm : float
        Tool distance (mm) above which a frame diverges.
    confirm_s : float
        How long the divergence must last before the alarm (at least two frames).
    blind_s : float
        How long without an estimate before a ``blind`` event.
    basis : str
        Where the numbers came from (printed at start).
    """

    deg: float
    mm: float
    confirm_s: float = 0.15
    blind_s: float = 1.0
    basis: str = "given"

    @classmethod
    def for_model(cls, model, arm, *, measure="auto", factor=None, deg=None, mm=None, **kwargs):
        """Thresholds from the model's own measured error; ``deg`` or ``mm`` override either.

        ``measure`` 'error': ``factor`` (default :data:`FACTOR`) times the model's mean angle
        error, and the tool distance that error makes at the arm's reach. 'tail': ``factor``
        (default :data:`TAIL_FACTOR`) times the divergence tail of its training run
        (:func:`divergence_tail`), in degrees and in mm, where the model measured it. 'auto':
        the tail for a CNN that measured one, else the mean error (:func:`default_measure`)."""
        if measure not in MEASURES or measure == "sequential":
            raise ValueError(f"Expected measure in {MEASURES[:1] + MEASURES[2:]}, got {measure!r}")
        tail = model_tail(model)
        if measure == "auto":
            measure = default_measure(model)
        if measure == "tail":
            if tail is None:
                raise MonitorError("the model's manifest holds no divergence tail (a model "
                                   "directory of format 0 may lack it, as may one trained on too "
                                   "short a run); use the mean error or give --max-deg and "
                                   "--max-mm")
            factor = TAIL_FACTOR if factor is None else factor
            derived_deg, derived_mm = factor * tail[0], factor * tail[1]
            basis = (f"{factor:g} x the {TAIL_PERCENTILE:g}th percentile of the divergence of the "
                     f"model's estimate over its training run, {tail[0]:.2f} deg / {tail[1]:.1f} mm")
        else:
            factor = FACTOR if factor is None else factor
            error, where = model_error_deg(model)
            reach_mm = 1000 * float(arm.lower_arm + arm.forearm)
            derived_deg = factor * error
            derived_mm = np.radians(derived_deg) * reach_mm
            basis = (f"{factor:g} x the model's {where} mean angle error {error:.2f} deg; the tool "
                     f"distance that makes at the arm's {reach_mm:.0f} mm reach")
            if tail is not None:
                basis += (f"; its training run's {TAIL_PERCENTILE:g}th-percentile divergence: "
                          f"{tail[0]:.2f} deg / {tail[1]:.1f} mm")
        if deg is not None or mm is not None:
            basis = "given" if deg is not None and mm is not None else basis + " (one given)"
        return cls(float(derived_deg if deg is None else deg),
                   float(derived_mm if mm is None else mm), basis=basis, **kwargs)

    def describe(self):
        return (f"alarm above {self.deg:.2f} deg or {self.mm:.1f} mm for {self.confirm_s:g} s; "
                f"blind after {self.blind_s:g} s without an estimate ({self.basis})")


@dataclass(frozen=True)
class SequentialTest:
    """A sequential test of each joint for a slip (a CUSUM of log-likelihood ratios).

    Each frame's difference between the estimate and the robot's state, per joint, is weighed
    as a draw from the model's held-out error at that pose and fit residual
    (``o3dtrack.estimators.errormap.ErrorScale``), shifted by a slip of ``fault_deg`` or more
    against not shifted: the log-likelihood ratio of the slip that best explains the frames
    since it would have begun, for each frame of the last :data:`EVIDENCE_S` seconds (or
    :data:`EVIDENCE_FRAMES`) it may have begun at (a generalised likelihood ratio). The test
    alarms when the evidence reaches ``nats`` and recovers when it is back under half of it.
    A frame adds at most :data:`FRAME_SHARE` of ``nats``: a small slip at a pose the model
    reads poorly takes a few frames to show, a large one two, a single lost fit none.

    Attributes
    ----------
    scale : o3dtrack.estimators.errormap.ErrorScale
    nats : float
        The evidence that alarms (the sensitivity: lower alarms sooner, and falsely more often).
    fault_deg : float
        The smallest slip looked for, degrees.
    blind_s : float
        How long without an estimate before a ``blind`` event.
    basis : str
    """

    scale: object
    nats: float = ALARM_NATS
    fault_deg: float = FAULT_DEG
    blind_s: float = 1.0
    basis: str = "the model's held-out errors"

    @classmethod
    def for_model(cls, model, *, nats=None, fault_deg=None, blind_s=1.0):
        scale = getattr(model, "error_scale_", None)
        if scale is None:
            raise MonitorError("the model holds no held-out errors for the sequential test; "
                               "learn them from a normal run with `o3dtrack train monitor`, or "
                               "use --thresholds error or tail, or give --max-deg and --max-mm")
        return cls(scale, float(ALARM_NATS if nats is None else nats),
                   float(FAULT_DEG if fault_deg is None else fault_deg), blind_s,
                   basis=f"the model's held-out errors: {scale.describe()}")

    def describe(self):
        return (f"alarm at {self.nats:g} nats of evidence of a slip of {self.fault_deg:g} deg or "
                f"more in a joint; blind after {self.blind_s:g} s without an estimate "
                f"({self.basis})")


class _Evidence:
    """The running evidence of a :class:`SequentialTest`: a generalised likelihood ratio over
    the frames of the last :data:`EVIDENCE_S` seconds, for a slip that began at each of them.

    For each joint and each frame the slip may have begun at, the slip is a step (the median
    of the differences since, at least the smallest slip looked for, ``fault_deg``) or a slip
    that grows (the differences' straight line in time over three frames or more since,
    starting near nothing and reaching ``fault_deg`` by now: a frozen log, an arm stopped as it
    moves, a drift), and the evidence is the sum over those
    frames of each one's log-likelihood ratio of that slip against none, each capped at
    :data:`FRAME_SHARE` of the alarm's; the larger of the two counts."""

    def __init__(self, test):
        self.test = test
        self.cap = FRAME_SHARE * test.nats
        self.least = np.radians(test.fault_deg)
        self.frames = collections.deque()

    def reset(self):
        self.frames.clear()

    def update(self, timestamp, error, pose, residual):
        """Add a frame's difference ``error`` (3,) radians at ``pose`` (3,) radians; returns
        the evidence (nats) and the joint it is largest for."""
        scale = np.maximum(self.test.scale.scale(pose, residual), LEAST_SCALE)
        self.frames.append((float(timestamp), np.asarray(error, float), scale))
        while len(self.frames) > EVIDENCE_FRAMES[1] or (
                len(self.frames) > EVIDENCE_FRAMES[0] and timestamp - self.frames[0][0] > EVIDENCE_S):
            self.frames.popleft()
        times = np.array([f[0] for f in self.frames])
        errors = np.array([f[1] for f in self.frames]).T      # (3, m)
        scales = np.array([f[2] for f in self.frames]).T
        m = errors.shape[1]
        # since[k, i]: frame i is at or after the slip's start k
        since = np.arange(m)[None, :] >= np.arange(m)[:, None]
        density = self.test.scale.log_density
        null = density(errors, scales)[:, None, :]

        def evidence(shift):
            """Per joint and start, the capped log-likelihood ratios summed since the start, of
            the slip ``shift`` (3, k, i) against none."""
            ratio = density(errors[:, None, :] - shift, scales[:, None, :]) - null
            return np.where(since[None], np.minimum(ratio, self.cap), 0.0).sum(axis=2)

        # a step: each suffix's median (NaN sorts last, so its n values come first)
        ordered = np.sort(np.where(since[None], errors[:, None, :], np.nan), axis=2)
        n = m - np.arange(m)
        rows = np.arange(m)
        step = 0.5 * (ordered[:, rows, (n - 1) // 2] + ordered[:, rows, n // 2])   # (3, k)
        step = np.where(step < 0, -1.0, 1.0) * np.maximum(np.abs(step), self.least)
        best = evidence(np.broadcast_to(step[:, :, None], (3, m, m)))
        if m > 2:
            # a slip that grows (the log frozen or the arm stopped as it moves, a drift): each
            # suffix's least-squares line in time, where it reaches the least slip by now
            t = np.where(since, times[None, :] - times[:, None], 0.0)            # (k, i)
            w = since.astype(float)
            count, st, stt = w.sum(axis=1), t.sum(axis=1), (t * t).sum(axis=1)
            se = np.where(since[None], errors[:, None, :], 0.0).sum(axis=2)        # (3, k)
            ste = np.where(since[None], errors[:, None, :] * t[None], 0.0).sum(axis=2)
            det = count * stt - st ** 2
            slope = np.where(det > 0, (count * ste - st * se) / np.where(det > 0, det, 1.0), 0.0)
            start = (se - slope * st) / count
            line = start[:, :, None] + slope[:, :, None] * t[None]                  # (3, k, i)
            now = np.abs(start + slope * t[:, -1][None])
            # a slip that grows starts near nothing: a line through lost fits of either sign
            # (a large value at its start) is none, nor is one through too few frames
            grows = (count >= 3)[None] & (now >= self.least) & (np.abs(start) <= 0.5 * now)
            ramp = np.where(grows, evidence(line), 0.0)
            best = np.maximum(best, ramp)
        per_joint = np.maximum(best.max(axis=1), 0.0)
        joint = int(per_joint.argmax())
        return float(per_joint[joint]), joint


def alarm_rule(model, arm, *, measure="auto", factor=None, deg=None, mm=None, confirm_s=0.15,
               blind_s=1.0, nats=None, fault_deg=None):
    """The monitor's rule for a model: fixed thresholds where ``deg`` or ``mm`` are given or
    ``measure`` is 'error' or 'tail' (:meth:`Thresholds.for_model`); the sequential test
    (:meth:`SequentialTest.for_model`) where ``measure`` is 'sequential' or ``nats`` or
    ``fault_deg`` is given, or by 'auto' where the model holds its held-out errors; else the
    thresholds of :func:`default_measure`. Options of both rules at once are refused."""
    if measure not in MEASURES:
        raise ValueError(f"Expected measure in {MEASURES}, got {measure!r}")
    given = deg is not None or mm is not None
    sequential = nats is not None or fault_deg is not None or measure == "sequential"
    if sequential and (given or measure in ("error", "tail")):
        raise MonitorError("the sequential test (--nats, --fault-deg, --thresholds sequential) "
                           "and fixed thresholds (--max-deg, --max-mm, --thresholds error or "
                           "tail) are two rules: give the options of one")
    if not given and (sequential or (
            measure == "auto" and getattr(model, "error_scale_", None) is not None)):
        return SequentialTest.for_model(model, nats=nats, fault_deg=fault_deg, blind_s=blind_s)
    return Thresholds.for_model(model, arm, measure=measure, factor=factor, deg=deg, mm=mm,
                                confirm_s=confirm_s, blind_s=blind_s)


def default_measure(model):
    """What a model's thresholds are a multiple of by default: 'tail' for a CNN that measured
    its divergence tail, else 'error'.

    A CNN's mean error is its network's on the validation frames, and for a fused model that of
    the fused network alone, while the monitor judges the estimate combined with each camera's
    network's, which errs less: a multiple of that mean lies well above what a normal run's
    estimate holds, and catches a slip late, where a multiple of the judged estimate's own tail
    does not. A graph model's tail is measured over the run its correction was fitted on, and
    is looser than its mean error's multiple where the training run is harder than the runs
    watched."""
    if getattr(model, "kind", None) == "cnn" and model_tail(model) is not None:
        return "tail"
    return "error"


def _measured(model):
    return {**(getattr(model, "training_", None) or {}), **(getattr(model, "metrics_", None) or {})}


def model_tail(model):
    """The divergence tail a model measured over its training run (:func:`divergence_tail`):
    (degrees, mm), or None for a model that did not."""
    tail = _measured(model).get("train_divergence_tail")
    try:
        values = (float(tail["deg"]), float(tail["mm"]))
    except (KeyError, TypeError, ValueError):
        return None
    return values if all(np.isfinite(v) and v > 0 for v in values) else None


def divergence_tail(arm, predicted, truth, timestamps, smoother=None, residuals=None):
    """The divergence a model's estimate kept under over its training run, as the monitor judges
    it (``predicted`` as the monitor trusts it, :func:`screened_run`, where it screens): the
    :data:`TAIL_PERCENTILE`-th percentile of the largest joint difference (degrees) and
    of the tool distance (mm) between the estimate and the truth. The estimate is the online
    Kalman filter's (``smoother``'s, each prediction trusted by its residual, as the tracker
    filters it) where one is given, and the truth is then put through the same filter steps,
    as the monitor puts the robot's state. The manifest's ``train_divergence_tail``.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    predicted, truth : ndarray, shape (n, 3), radians, NaN where none (consecutive frames)
    timestamps : ndarray, shape (n,), seconds
    smoother : o3dtrack.estimators.smoothing.KalmanSmoother, optional
    residuals : ndarray, shape (n,), metres, NaN where none, optional

    Returns
    -------
    dict or None
        ``percentile``, ``deg``, ``mm`` and ``frames`` (those with an estimate and a true
        state); None with fewer than :data:`TAIL_MIN_FRAMES` of them.
    """
    estimate = np.asarray(predicted, float)
    truth = np.asarray(truth, float)
    # the monitor judges only frames with an estimate: not those the filter coasts over
    use = np.isfinite(estimate).all(axis=1) & np.isfinite(truth).all(axis=1)
    if smoother is not None:
        estimate, truth = smoother.filter_echoed(estimate, truth, np.asarray(timestamps, float),
                                                 residuals)
        use &= np.isfinite(estimate).all(axis=1) & np.isfinite(truth).all(axis=1)
    if use.sum() < TAIL_MIN_FRAMES:
        return None
    # clipped to the arm's limits as TrackResult and the monitor clip them
    estimate, truth = (np.clip(a[use], arm.limits[:, 0], arm.limits[:, 1]) for a in (estimate, truth))
    deg = np.degrees(np.abs(estimate - truth)).max(axis=1)
    mm = 1000 * np.linalg.norm(arm.tool_from_angles(estimate) - arm.tool_from_angles(truth),
                               axis=1)
    return {"percentile": TAIL_PERCENTILE, "deg": round(float(np.percentile(deg, TAIL_PERCENTILE)), 4),
            "mm": round(float(np.percentile(mm, TAIL_PERCENTILE)), 3), "frames": int(use.sum())}


def screened_run(arm, predicted, residuals, clouds):
    """A run's raw estimates (n, 3), radians, as the monitor trusts them (:meth:`Monitor.screen`,
    over the run in order): NaN where it would take the estimate for an occluded miss.
    ``residuals`` (n,) metres, NaN where none (None: a model that has none, a CNN);
    ``clouds``: each estimate's cloud."""

    screen = Monitor(arm, None, None)
    out = np.array(predicted, dtype=float)
    residuals = np.full(len(out), np.nan) if residuals is None else residuals
    for i, (angles, residual, points) in enumerate(zip(out, residuals, clouds)):
        if not np.isfinite(angles).all():
            continue
        result = TrackResult("ok", angles, residual=float(residual) if np.isfinite(residual)
                             else None)
        if screen.screen(result, points).status != "ok":
            out[i] = np.nan
    return out


def model_error_deg(model):
    """The model's own measured mean angle error (degrees) and where it was measured: the
    CNN's validation error, the graph model's corrected error over its training run."""
    metrics = _measured(model)
    for key, where in (("best_val_mae_deg", "validation"),
                       ("train_mae_deg_corrected", "training-run")):
        value = metrics.get(key)
        if value is not None:
            error = float(np.mean(value))
            if np.isfinite(error) and error > 0:
                return error, where
    raise MonitorError("the model's manifest holds no measured error to derive the thresholds "
                       "from; give --max-deg and --max-mm")


# ---------------------------------------------------------------------------- the monitor
@dataclass
class Check:
    """One frame's monitor verdict: the status of its row (None keeps the tracker's), the
    values of :data:`MONITOR_COLUMNS` (None for empty), and the event it raised, if any."""

    status: str | None
    values: tuple
    event: dict | None = None
    #: The frame's own estimate's divergence as the rule judged it (degrees, mm; None where
    #: not judged) and, with a sequential test, its evidence (nats).
    judged: tuple = (None, None)
    evidence: float | None = None


class Monitor:
    """Compare each frame's estimate with the robot's reported state (see the module).

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    robot : RobotLog or LiveRobot
    thresholds : Thresholds
    """

    columns = MONITOR_COLUMNS

    def __init__(self, arm, robot, thresholds):
        self.arm, self.robot, self.thresholds = arm, robot, thresholds
        self._evidence = _Evidence(thresholds) if isinstance(thresholds, SequentialTest) else None
        self.reset()

    def reset(self):
        if self._evidence is not None:
            self._evidence.reset()
        self._above_since = None   # when the divergence went above the thresholds
        self._echo = None          # the robot's state through the estimate's filter (6,)
        self._blind_since = None
        self.diverged = self.blind = self.silent = self.occluded = False
        self.events = []
        self._frames_above = 0
        # the trusted estimates' residuals and unexplained shares, and their medians
        self._history = [collections.deque(maxlen=RESIDUAL_WINDOW) for _ in range(2)]
        self._typical = [None, None]
        self._counts = [0, 0]

    def screen(self, result, points=None):
        """A raw estimate as the monitor trusts it, before the tracker's filter sees it: the
        estimate itself, or an 'occluded' miss where it does not explain its cloud, against the
        run's typical estimate (its share of unexplained points, ``o3dtrack.estimators.graphfit.unexplained``,
        and its fit residual; a measure a result lacks, and the first few results, pass). The
        filter then steps over it as over any miss, and is not dragged off by it."""

        if result.status != "ok":
            return result
        share = None if points is None else unexplained(self.arm, points, result.angles)
        values = (result.residual, share)
        beyond = (lambda x, typical: x > OCCLUDED_FACTOR * typical,
                  lambda x, typical: x > typical + OCCLUDED_SHARE)
        for k, value in enumerate(values):
            if value is not None and self._typical[k] is not None and beyond[k](value,
                                                                                self._typical[k]):
                return TrackResult("occluded", residual=result.residual)
        for k, value in enumerate(values):
            if value is None:
                continue
            self._history[k].append(value)
            self._counts[k] += 1
            if self._counts[k] % 10 == 0:  # the median moves slowly: taken every tenth value
                self._typical[k] = float(np.median(self._history[k]))
        return result

    def check(self, index, timestamp, result, arrived=None):
        """The verdict on one frame: its result (:meth:`screen`-ed, after the tracker's
        filter)."""
        t = float(timestamp) if np.isfinite(timestamp) else (arrived or 0.0)
        state, age = self.robot.at(timestamp, arrived)
        stale = state is not None and age > STALE * self.robot.interval
        judged = self._filtered_state(result, None if stale else state)
        robot_values = (None,) * 3 if state is None else tuple(float(v) for v in state)
        event = None
        if state is None:
            if not self.silent:
                self.silent = True
                event = self._event("robot_silent", index, t, reason=getattr(
                    getattr(self.robot, "error", None), "args", [""])[0] or None)
            return Check("robot_silent", robot_values + (None, None), event)
        if self.silent:
            self.silent = False
            event = self._event("robot_back", index, t)
        seen = result.status == "ok"
        if seen:
            reference = state if judged is None else judged
            deg, mm = self._divergence(result.angles, reference, result.tool)
        else:
            deg = mm = None
        if stale:
            # a state a few polls old is where the arm was, not where it is: not judged
            self._above_since, self._frames_above = None, 0
            return Check("diverged" if self.diverged else None, robot_values + (deg, mm), event)
        if result.status == "occluded" and not self.occluded:
            self.occluded = True
            event = self._event("occluded", index, t, residual_mm=None if result.residual is None
                                else round(1000 * result.residual, 2))
        if not seen:
            self._above_since, self._frames_above = None, 0
            self._blind_since = t if self._blind_since is None else self._blind_since
            if not self.blind and t - self._blind_since >= self.thresholds.blind_s:
                self.blind = True
                event = self._event("blind", index, t, since_s=round(self._blind_since, 6))
            return Check("blind" if self.blind else None, robot_values + (None, None), event)
        if self.blind:
            event = self._event("seen", index, t)
        self._blind_since, self.blind, self.occluded = None, False, False
        # the frame's own estimate against the state at the frame: the filter's lag is not in it
        own = result.angles if result.observed is None else result.observed
        if result.observed is None and result.filter_step is None:
            own_deg, own_mm = deg, mm
        else:
            own_deg, own_mm = self._divergence(own, state)
        error = np.radians(np.degrees(own) - state)
        joint = int(np.abs(error).argmax())
        evidence = None
        if self._evidence is not None:
            evidence, joint = self._evidence.update(t, error, np.radians(state), result.residual)
            alarm = evidence >= self.thresholds.nats * (1 - 1e-9)
            clear = evidence < 0.5 * self.thresholds.nats
            since = None
        else:
            above = own_deg > self.thresholds.deg or own_mm > self.thresholds.mm
            if above:
                self._above_since = t if self._above_since is None else self._above_since
                self._frames_above += 1
            else:
                self._above_since, self._frames_above = None, 0
            alarm = (above and self._frames_above >= 2
                     and t - self._above_since >= self.thresholds.confirm_s)
            clear, since = not above, self._above_since
        told = {"divergence_deg": round(deg, 3), "divergence_mm": round(mm, 2),
                "evidence_nats": None if evidence is None else round(evidence, 2)}
        if alarm and not self.diverged:
            self.diverged = True
            event = self._event("diverged", index, t, **told, joint=joint,
                                since_s=None if since is None else round(since, 6))
        elif clear and self.diverged:
            self.diverged = False
            event = self._event("recovered", index, t, **told)
        return Check("diverged" if self.diverged else None, robot_values + (deg, mm), event,
                     (own_deg, own_mm), evidence)

    def _divergence(self, angles, reference_deg, tool=None):
        """The largest joint difference (degrees) and the tool's distance (mm) of ``angles``
        (radians) from ``reference_deg``."""
        angles = np.clip(angles, self.arm.limits[:, 0], self.arm.limits[:, 1])
        tool = self.arm.tool_from_angles(angles) if tool is None else np.asarray(tool)
        deg = float(np.abs(np.degrees(angles) - reference_deg).max())
        mm = float(1000 * np.linalg.norm(tool - self.arm.tool_from_angles(np.radians(reference_deg))))
        return deg, mm

    def _filtered_state(self, result, state):
        """The robot's state (degrees) put through the online filter's step that gave the
        estimate (``result.filter_step``, :meth:`o3dtrack.estimators.smoothing.FilterStep.echo`), so
        that the filter's lag behind the motion is in both; None where there is none, and
        ``state`` itself for an estimate not filtered."""
        step = result.filter_step
        if step is None:
            self._echo = None
            return state
        self._echo = step.echo(self._echo, None if state is None else np.radians(state))
        if self._echo is None:
            return None
        # clipped to the arm's limits as the estimate is (TrackResult.from_angles)
        return np.degrees(np.clip(self._echo[:3], self.arm.limits[:, 0], self.arm.limits[:, 1]))

    def _event(self, kind, index, timestamp, **extra):
        event = {"event": kind, "frame": int(index), "timestamp_s": round(float(timestamp), 6),
                 **{k: v for k, v in extra.items() if v is not None}}
        self.events.append(event)
        return event


class RobotColumns:
    """What ``track --robot`` adds to each row: the robot's reported state beside the
    estimate, with no verdict."""

    columns = ROBOT_COLUMNS

    def __init__(self, robot):
        self.robot = robot
        self.events = []

    def reset(self):
        pass

    def check(self, index, timestamp, result, arrived=None):
        state, _ = self.robot.at(timestamp, arrived)
        return Check(None, (None,) * 3 if state is None else tuple(float(v) for v in state))


def open_robot(spec, *, rate_hz=25.0, stack=None):
    """The robot's state named by ``spec``: a robot_state.csv, or a serial port polled live.

    ``stack`` (an ExitStack) closes the port at the end."""
    from pathlib import Path

    path = Path(str(spec))
    if path.suffix.lower() == ".csv" or path.is_file():
        if not path.exists():
            raise MonitorError(f"{path}: robot log not found")
        return RobotLog.from_csv(path)
    robot = UArm.open(spec)
    if stack is not None:
        stack.enter_context(robot)
    live = LiveRobot(robot, rate_hz=rate_hz)
    if stack is not None:
        stack.callback(live.close)
    return live
