"""Faults injected into a recorded run, to measure the safety monitor (``bench monitor``).

The recording's robot log is the truth of where the arm is in its images. A fault makes the
robot's reported state and the images disagree, as they would on a real rig:

- **lost steps**: from a moment on, the arm stands an offset away in one joint from where the
  robot reports it (the log is shifted, the images are not);
- **collision**: from a moment on, the arm in the images stops (the frame of that moment repeats
  with the later times) while the robot's log moves on;
- **frozen log**: from a moment the arm moves off, the robot reports the same state (a stalled
  controller, a dead port that still answers);
- **drift**: from a moment on, the reported state of one joint drifts away at 1 degree per
  second;
- **occlusion**: a hand-sized object 15 cm in front of the arm covers part of it for a while
  (no fault: the monitor should not alarm, and may go blind).

``o3dtrack bench alarms`` puts the same faults (:func:`faulty_log`, :func:`plan_faults`) into
hours of simulated runs.

A fault is due once the difference it makes reaches the size the monitor must catch (3 degrees
in a joint or 15 mm at the tool, :data:`FAULT_DEG` and :data:`FAULT_MM`), and is detected by the
first alarm at or after its start.

With several cameras' recordings of the run, each time step is the first camera's frame with the
others' nearest in time (a fused tracker's step). A collision stops the arm in every camera; the
hand stands in front of the first camera only, so the others still see the arm.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from o3dtrack.io.matching import FusedItem, recording_steps
from o3dtrack.tracking.loop import filtered
from o3dtrack.tracking.monitor import Monitor, RobotLog

#: The fault size the monitor must catch, its detection target: degrees in a joint, mm at the tool.
FAULT_DEG, FAULT_MM = 3.0, 15.0
#: Seconds tracked before a collision, so that the tracker and its filter have warmed up.
WARM_S = 3.0
#: The radius of the occluding hand, metres.
HAND_M = 0.06


#: The faults put into each run, each ``FAULTS_PER_RUN`` times: (kind, size).
FAULT_KINDS = (("step", 2.0), ("step", 3.0), ("step", 6.0), ("frozen log", None),
               ("stopped arm", None), ("drift", 1.0))
FAULTS_PER_RUN = 2
#: Seconds after a fault's start an alarm is waited for.
WINDOW_S = 8.0
#: A frozen log or a stopped arm starts as the arm moves off: at least this fast (deg/s) for
#: the next ``MOVING_S`` seconds.
MOVING_DEG_S, MOVING_S = 10.0, 0.5


@dataclass
class Fault:
    """A fault put into a run: its kind (one of :data:`FAULT_KINDS`), size (degrees, or
    degrees per second for a drift), start (seconds, frame clock), and the joint and sign of a
    step or a drift."""

    kind: str
    size: float | None
    start: float
    joint: int | None = None
    sign: float = 1.0

    @property
    def label(self):
        if self.kind == "step":
            return f"step {self.size:g} deg"
        if self.kind == "drift":
            return f"drift {self.size:g} deg/s"
        return self.kind


def _with_sample(log, t):
    """A log (times, angles) with a sample just before ``t`` and one at ``t`` (interpolated),
    so that a fault from ``t`` on starts at ``t`` and not at the log's next sample."""
    times, angles = log
    new = np.array([t - 1e-6, t])
    at = np.stack([np.interp(new, times, angles[:, j]) for j in range(3)], axis=1)
    order = np.argsort(np.concatenate([times, new]), kind="stable")
    return np.concatenate([times, new])[order], np.concatenate([angles, at])[order]


def faulty_log(log, fault):
    """The robot's log (times, angles degrees) as it reads with ``fault``: a step or a drift
    in one joint from its start, or its values frozen from its start; the log as it is for a
    stopped arm (the images change, not the log)."""
    times, angles = _with_sample(log, fault.start)
    angles = angles.copy()
    after = times >= fault.start
    if fault.kind == "step":
        angles[after, fault.joint] += fault.sign * fault.size
    elif fault.kind == "drift":
        angles[after, fault.joint] += fault.sign * fault.size * (times[after] - fault.start)
    elif fault.kind == "frozen log":
        angles[after] = angles[np.flatnonzero(after)[0]]
    return times, angles


def plan_faults(stamps, log, seed, per_kind=FAULTS_PER_RUN):
    """The faults of a run, ``per_kind`` of each kind, at random moments (a frozen log and a
    stopped arm as the arm moves off, :data:`MOVING_DEG_S`), each with a random joint and sign
    where it has them."""
    rng = np.random.default_rng(seed)
    times, angles = log
    low, high = stamps[0] + WARM_S, stamps[-1] - WINDOW_S
    if high <= low:  # too short a run to warm up and wait for an alarm
        return []
    grid = np.arange(low, high, 0.05)
    speed = np.abs(np.stack([np.gradient(np.interp(grid, times, angles[:, j]), grid)
                             for j in range(3)], axis=1)).max(axis=1)
    # moving off: at least this fast for the next MOVING_S
    ahead = int(round(MOVING_S / 0.05))
    fast = speed >= MOVING_DEG_S
    moving = grid[[fast[k:k + ahead].all() for k in range(len(grid))]]
    faults = []
    for kind, size in FAULT_KINDS:
        for _ in range(per_kind):
            pool = moving if kind in ("frozen log", "stopped arm") and len(moving) else grid
            faults.append(Fault(kind, size, float(rng.choice(pool)), int(rng.integers(3)),
                                float(rng.choice([-1.0, 1.0]))))
    return faults


@dataclass
class FaultResult:
    kind: str
    start: float          # when the fault began, seconds (frame clock)
    due: float | None     # when it reached FAULT_DEG / FAULT_MM (None: it never did)
    alarm: float | None   # the first alarm at or after the start
    detail: str = ""
    offset_deg: float | None = None  # a lost-steps fault's slip

    @property
    def delay(self):
        if self.due is None or self.alarm is None:
            return None
        return max(0.0, self.alarm - self.due)


def run_tracker(tracker, frames, smoother, screen):
    """The online-filtered results of consecutive frames (a fresh tracker and filter), each raw
    estimate screened by the monitor ``screen`` (reset first) before the filter sees it, and
    the seconds the screening took."""
    tracker.reset()
    screen.reset()
    online = None if smoother is None else smoother.online()
    out, spent = [], 0.0
    for frame in frames:
        points, raw = tracker.track(frame)
        started = time.perf_counter()
        raw = screen.screen(raw, points)
        spent += time.perf_counter() - started
        out.append(raw if online is None else filtered(raw, online, tracker.arm, frame.timestamp))
    return out, spent


def replay(monitor, stamps, results):
    """Run a monitor over tracked results; returns its checks."""
    monitor.reset()
    return [monitor.check(k, t, r) for k, (t, r) in enumerate(zip(stamps, results))]


def first_alarm(checks, stamps, after):
    for check, t in zip(checks, stamps):
        if t >= after and check.event is not None and check.event["event"] == "diverged":
            return float(t)
    return None


def held_divergence(checks, stamps, confirm_s, column):
    """The largest divergence of a run, as fixed thresholds judge it (each frame's own
    estimate, ``Check.judged``), that stayed at or above itself for the monitor's confirm window
    (two frames or more, spanning ``confirm_s``): the run raises no alarm on that measure with
    a threshold above it, and does with one below. ``column`` 3 is degrees, 4 millimetres
    (:data:`o3dtrack.tracking.monitor.MONITOR_COLUMNS`'s order); a frame without one ends a
    stretch. NaN for a run with no such window."""
    values = [c.judged[column - 3] for c in checks]
    best = np.nan
    for i, first in enumerate(values):
        if first is None:
            continue
        low = first
        for j in range(i + 1, len(values)):
            if values[j] is None:
                break
            low = min(low, values[j])
            if stamps[j] - stamps[i] >= confirm_s:
                best = low if np.isnan(best) else max(best, low)
                break
    return float(best)


def tool_mm(arm, deg):
    return 1000 * arm.tool_from_angles(np.radians(deg))


def fault_size(arm, reported_deg, true_deg):
    """The divergence a fault makes: largest joint difference (deg), tool distance (mm)."""
    deg = np.abs(np.asarray(reported_deg) - np.asarray(true_deg)).max()
    return deg, float(np.linalg.norm(tool_mm(arm, reported_deg) - tool_mm(arm, true_deg)))


def lost_steps(log, joint, offset_deg, start):
    """The robot's log of a run in which the arm slipped ``offset_deg`` in ``joint`` at
    ``start``: the robot reports the unslipped angle, the arm stands at the slipped one."""
    angles = log.angles.copy()
    angles[log.times >= start, joint] -= offset_deg
    return RobotLog(log.times, angles, silent_s=log.silent_s, name=log.name)


def occluded(frame, centre, radius_px, in_front_m=0.15):
    """The frame with a disc (a hand) ``in_front_m`` nearer the camera than the arm behind it."""
    h, w = frame.depth.shape
    v, u = np.ogrid[:h, :w]
    disc = (u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius_px ** 2
    depth = frame.depth.copy()
    behind = depth[disc & (depth > 0)]
    if not len(behind):
        return frame
    near = max(np.median(behind) - in_front_m * frame.depth_scale, 0.2 * frame.depth_scale)
    depth[disc] = np.uint16(near)
    color = frame.color.copy()
    color[disc] = (205, 160, 130)
    return replace(frame, depth=depth, color=color, mask=None)


def run_steps(recordings):
    """A run's time steps, in memory, with the frames' masks
    (:func:`o3dtrack.io.matching.recording_steps`)."""
    return list(recording_steps(recordings, mask=True))


def _frames_of(step):
    return step.frames if isinstance(step, FusedItem) else [step]


def held(step, index, timestamp):
    """``step``'s images as the step ``index`` at ``timestamp`` (the arm stopped while the
    clock went on)."""
    if not isinstance(step, FusedItem):
        return replace(step, index=index, timestamp=timestamp)
    frames = [None if f is None else replace(f, index=index, timestamp=timestamp)
              for f in step.frames]
    return FusedItem(index, timestamp, frames)


def due_time(arm, times, reported, true):
    """The first of ``times`` at which a fault is due: the robot's ``reported`` and the arm's
    ``true`` states there (degrees, one per time; None where none) :data:`FAULT_DEG` or
    :data:`FAULT_MM` apart; None if never."""
    for t, said, was in zip(times, reported, true):
        if said is None or was is None:
            continue
        deg, mm = fault_size(arm, said, was)
        if deg >= FAULT_DEG or mm >= FAULT_MM:
            return float(t)
    return None


def _covered(step, centre, radius_px):
    """``step`` with a hand in front of the arm in its first camera's image."""
    if not isinstance(step, FusedItem):
        return occluded(step, centre, radius_px)
    return replace(step, frames=[occluded(step.frames[0], centre, radius_px), *step.frames[1:]])


def bench_monitor(recordings, tracker, smoother, thresholds, *, faults=12, seed=0, log=None):
    """The monitor on a recorded run: false alarms on the run as it is, and the injected faults.

    ``recordings``: one Recording, or the cameras' Recordings of one run for a fused tracker
    (:class:`o3dtrack.tracking.trackers.FusedTracker`); the first one's clock and robot log count.

    Returns
    -------
    dict
        ``frames``, ``false_alarms`` (alarms on the run as recorded), ``max_deg``/``max_mm``
        (its largest divergence), ``held_deg``/``held_mm`` (the largest held for the confirm
        window, :func:`held_divergence`: the thresholds above which it raises none), ``ms``
        (the monitor's own time per frame: screening and checking), ``faults`` (a list of
        FaultResult) and ``occlusions`` (per occlusion, the alarms and blind events it raised).
    """
    log = log or (lambda line: None)
    arm = tracker.arm
    rng = np.random.default_rng(seed)
    recording = recordings[0]
    stamps = np.asarray(recording.timestamps, float)
    truth = RobotLog(*recording.robot_state, name=str(recording.path / "robot_state.csv"))
    log(f"tracking {len(recording)} frames of {', '.join(str(r.path) for r in recordings)}")
    frames = run_steps(recordings)
    results, screening = run_tracker(tracker, frames, smoother, Monitor(arm, truth, thresholds))
    monitor = Monitor(arm, truth, thresholds)
    started = time.perf_counter()
    checks = replay(monitor, stamps, results)
    ms = 1000 * (time.perf_counter() - started + screening) / max(len(checks), 1)
    normal = [c for c in checks if c.values[3] is not None]
    confirm_s = getattr(thresholds, "confirm_s", 0.15)
    out = {"frames": len(frames), "false_alarms": sum(e["event"] == "diverged"
                                                      for e in monitor.events),
           "max_deg": max((c.values[3] for c in normal), default=np.nan),
           "max_mm": max((c.values[4] for c in normal), default=np.nan), "ms": ms, "faults": [],
           "held_deg": held_divergence(checks, stamps, confirm_s, 3),
           "held_mm": held_divergence(checks, stamps, confirm_s, 4)}
    span = (stamps[0] + WARM_S, stamps[-1] - 3.0)
    period = float(np.median(np.diff(stamps)))

    # lost steps: the tracked run as it is, against a shifted log
    for k in range(faults):
        joint, offset = k % 3, FAULT_DEG * (1 + (k // 3) % 2) * rng.choice([-1, 1])
        start = float(rng.uniform(*span))
        checks = replay(Monitor(arm, lost_steps(truth, joint, offset, start), thresholds),
                        stamps, results)
        alarm = first_alarm(checks, stamps, start)
        out["faults"].append(FaultResult("lost steps", start, start, alarm,
                                         f"joint {joint} {offset:+.0f} deg", float(offset)))

    # a frozen log and a drift: the tracked run as it is, against a log that says otherwise
    log_arrays = (truth.times, truth.angles)
    planned = [f for f in plan_faults(stamps, log_arrays, seed, per_kind=faults)
               if f.kind in ("frozen log", "drift")]
    for fault in planned:
        reported = RobotLog(*faulty_log(log_arrays, fault), silent_s=truth.silent_s)
        checks = replay(Monitor(arm, reported, thresholds), stamps, results)
        after = stamps[stamps >= fault.start]
        due = due_time(arm, after, [reported.at(t)[0] for t in after],
                       [truth.at(t)[0] for t in after])
        out["faults"].append(FaultResult(fault.label, fault.start, due,
                                         first_alarm(checks, stamps, fault.start),
                                         "" if fault.kind != "drift" else f"joint {fault.joint}"))

    # collisions: the images stop at `start`, the log moves on
    for _ in range(faults):
        start = float(rng.uniform(*span))
        i0 = int(np.searchsorted(stamps, start))
        first = int(np.searchsorted(stamps, start - WARM_S))
        last = min(len(frames), i0 + int(round(3.0 / period)))
        segment = frames[first:i0] + [held(frames[i0], frames[i].index, frames[i].timestamp)
                                      for i in range(i0, last)]
        seg_stamps = stamps[first:last]
        seg_results, _ = run_tracker(tracker, segment, smoother, Monitor(arm, truth, thresholds))
        checks = replay(Monitor(arm, truth, thresholds), seg_stamps, seg_results)
        moved_on = seg_stamps[i0 - first:]
        due = due_time(arm, moved_on, [truth.at(t)[0] for t in moved_on],
                       [truth.at(stamps[i0])[0]] * len(moved_on))
        alarm = first_alarm(checks, seg_stamps, stamps[i0])
        out["faults"].append(FaultResult("collision", float(stamps[i0]), due, alarm))

    # occlusion: a hand over the arm for a second, no fault
    occlusions = []
    for _ in range(faults):
        start = float(rng.uniform(*span))
        i0 = int(np.searchsorted(stamps, start))
        first = int(np.searchsorted(stamps, start - WARM_S))
        last = min(len(frames), i0 + int(round(1.0 / period)))
        end = min(len(frames), last + int(round(1.0 / period)))
        seen = _frames_of(frames[i0])[0]
        pixels = np.argwhere(seen.mask == 255) if seen.mask is not None else []
        if not len(pixels):
            continue
        v, u = pixels[rng.integers(len(pixels))]
        z = np.median(seen.depth[(seen.mask == 255) & (seen.depth > 0)]) / seen.depth_scale
        radius = seen.K[0, 0] * HAND_M / max(z, 0.3)
        segment = (frames[first:i0] + [_covered(f, (u, v), radius) for f in frames[i0:last]]
                   + frames[last:end])
        monitor = Monitor(arm, truth, thresholds)
        replay(monitor, stamps[first:end],
               run_tracker(tracker, segment, smoother, Monitor(arm, truth, thresholds))[0])
        events = [e["event"] for e in monitor.events if e["timestamp_s"] >= stamps[i0]]
        occlusions.append({"alarms": events.count("diverged"), "blind": events.count("blind"),
                           "frames": last - i0})
    out["occlusions"] = occlusions
    return out
