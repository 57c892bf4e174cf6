"""The tracking loop: frames from a source -> tracker -> Kalman filter -> the output CSV.

:func:`track_source` is the one loop behind ``o3dtrack track`` and the demo. Each row is written
and flushed as its frame is done, so an interruption loses none; a frame that cannot be read, has
no depth or no arm is a row with that status and the stream goes on. With offline smoothing the
rows are written filtered (online) as they come, and the file is replaced at the end, atomically,
by the smoothed run. An interrupted run is taken up from its file's whole rows (``resume``).
"""

from __future__ import annotations

import gc
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np

from o3dtrack.io.output import TrackWriter, resume_point, rewrite_track, track_columns
from o3dtrack.io.recording import check_depth_scale
from o3dtrack.io.result import TrackResult
from o3dtrack.io.sources import BadFrame
from o3dtrack.tracking.monitor import Monitor
from o3dtrack.tracking.trackers import FusedTracker

SMOOTHING = ("auto", "offline", "online", "none")


def smoothed(results, smoother, arm, timestamps=None):
    """Offline: the results of a whole run with the angles of the ok frames smoothed."""
    angles = np.array([r.angles if r.status == "ok" else np.full(3, np.nan) for r in results])
    if not len(results) or not np.isfinite(angles).any():
        return list(results)
    out = smoother.smooth(angles.reshape(-1, 3), timestamps, _residuals(results))
    return [replace(TrackResult.from_angles(a, arm, r.residual), cameras=r.cameras)
            if r.status == "ok" else r for r, a in zip(results, out)]


def _residuals(results):
    """Each result's residual (metres), NaN where it has none: what the smoother weighs it by."""
    return np.array([np.nan if r.status != "ok" or r.residual is None else r.residual
                     for r in results], float)


def filtered(result, online, arm, timestamp=None):
    """Online: one frame's result after the Kalman update (misses update with no observation),
    with the filter's step."""
    ok = result.status == "ok"
    angles = online.update(result.angles if ok else None, timestamp,
                           result.residual if ok else None)
    if result.status != "ok":
        return replace(result, filter_step=online.step)
    return replace(TrackResult.from_angles(angles, arm, result.residual), cameras=result.cameras,
                   filter_step=online.step, observed=result.angles)


def smoothing_mode(smooth, smoother, live):
    """The smoothing a run gets: ``smooth`` (one of :data:`SMOOTHING`), with 'auto' online for a
    live source and offline for a recording, and 'none' without a smoother."""
    if smooth not in SMOOTHING:
        raise ValueError(f"Expected smooth in {SMOOTHING}, got {smooth!r}")
    if smoother is None or smooth == "none":
        return "none"
    if smooth == "auto":
        return "online" if live else "offline"
    return smooth


@contextmanager
def _frozen_heap(enabled):
    """What is alive before a live stream left out of Python's cyclic collections during it. A
    full collection walks every object alive, the libraries' included (torch and numba hold
    hundreds of thousands) with every thread stopped, long enough to drop a dozen camera frames.
    What exists before the stream is not its garbage."""
    if not enabled:
        yield
        return
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def _resume(run, source, output, columns, arm, online, hold, keep, monitor):
    """Take up what an interrupted ``output`` holds (``o3dtrack.io.output.resume_point``): its rows
    counted and in ``run`` as a run's own are (``hold``: the frames and raw results, ``keep``:
    the written ones too); the online filter run over their angles; the source started after
    their last frame. Returns the Resumed rows (None: no file, start afresh)."""
    if source.live:
        raise ValueError("only a recorded source can be resumed: a live camera's frames are gone")
    if monitor is not None:
        raise ValueError("a monitored run cannot be resumed: its verdicts need the frames before")
    resumed = resume_point(output, columns, arm)
    if resumed is None or resumed.offset == 0:
        return None
    for index, stamp, result, _ in resumed.rows:
        if online is not None:
            ok = result.status == "ok"
            online.update(result.angles if ok else None, stamp if np.isfinite(stamp) else None,
                          result.residual if ok else None)
        run.counts[result.status] = run.counts.get(result.status, 0) + 1
        run.rows += 1
        if hold:
            run.frames.append((index, stamp))
            run.raw.append(result)
        if keep:
            run.online.append(result)
    if hasattr(source, "start_at"):
        source.start_at(resumed.last_frame + 1)
    return resumed


def _check_scales(item, source, unchecked):
    """Each camera's first frame with depth through ``check_depth_scale``; ``unchecked`` holds
    the positions of the cameras (of a fused item's frames) not checked yet."""
    if not unchecked:
        return
    frames = getattr(item, "frames", [item])
    names = [s.name for s in getattr(source, "sources", [source])]
    for k in list(unchecked):
        frame = frames[k] if k < len(frames) else None
        if getattr(frame, "depth", None) is not None and (frame.depth > 0).any():
            check_depth_scale(frame, names[k])
            unchecked.discard(k)


@dataclass
class TrackRun:
    """What :func:`track_source` did.

    Attributes
    ----------
    frames : list of (index, timestamp)
    raw : list of TrackResult
        The tracker's estimate of each frame.
    online : list of TrackResult
        What was written as each frame came (the online filter's output, or ``raw``).
    final : list of TrackResult
        What the file holds at the end (offline smoothed, or ``online``).
    checks : list of o3dtrack.tracking.monitor.Check
        With a monitor, its verdict on each frame.
    events : list of dict
        With a monitor, the events it raised.
    mode : str
        The smoothing applied: 'offline', 'online' or 'none'.
    ended : str or None
        Why the source stopped before its end (a truncated file), or None.
    seconds : float
    rows : int
        Rows written.
    complete : bool
        Resumed, the output held every frame already: nothing was done.
    counts : dict of str to int
        Rows per status, in order of first appearance.

    Without ``keep`` (:func:`track_source`) the lists stay empty, but for what offline smoothing
    needs at the end: a run of days holds no more than its counts.
    """

    frames: list = field(default_factory=list)
    raw: list = field(default_factory=list)
    online: list = field(default_factory=list)
    final: list = field(default_factory=list)
    checks: list = field(default_factory=list)
    events: list = field(default_factory=list)
    mode: str = "none"
    ended: str | None = None
    seconds: float = 0.0
    rows: int = 0
    counts: dict = field(default_factory=dict)
    complete: bool = False

    @property
    def fps(self):
        return self.rows / max(self.seconds, 1e-9)


def track_source(source, tracker, output, *, smoother=None, smooth="auto", max_frames=None,
                 monitor=None, on_row=None, on_event=None, on_frame=None, on_bad_frame=None,
                 progress=None, stop=None, keep=True, resume=False):
    """Track every frame of ``source`` and write the output CSV (``o3dtrack.io.output``).

    Parameters
    ----------
    source : o3dtrack.io.sources.Source
        Yields frames or BadFrame items; ``source.live`` and ``source.ended`` are read.
    tracker : GraphTracker or CnnTracker
    output : str or Path
        The CSV to write.
    smoother : KalmanSmoother or None
    smooth : one of :data:`SMOOTHING`
    max_frames : int or None
        Stop after this many frames.
    monitor : o3dtrack.tracking.monitor.Monitor or RobotColumns, optional
        Adds its columns to each row (the robot's state, the divergence) and its status (an
        alarm). Its verdict is on what is written as the frame comes, so a monitor with a
        verdict refuses offline smoothing.
    on_row : callable(dict) or None
        Each row as written (with the monitor's columns), e.g. to print it as JSON.
    on_event : callable(dict) or None
        Each monitor event as it is raised.
    on_frame : callable(n, index, points, result) or None
        Each frame's cloud (None when there is none) and the written result, e.g. snapshots.
    on_bad_frame : callable(BadFrame) or None
    progress : callable(done, fps) or None
        After each frame.
    stop : callable(TrackRun) -> bool, optional
        Asked after each frame; True ends the run there (e.g. at the first alarm).
    keep : bool
        Keep every frame's results in the returned run (False: only what offline smoothing
        needs, for runs that go on for days).
    resume : bool
        Go on from the whole rows ``output`` already holds (a run that was stopped): its frames
        are not tracked again, the filter takes up their angles, and the new rows follow them.
        For recorded sources, without a monitor.

    Returns
    -------
    TrackRun
    """
    mode = smoothing_mode(smooth, smoother, source.live)
    if mode == "offline" and isinstance(monitor, Monitor):
        raise ValueError("a monitor judges each frame as it comes: smooth 'online' or 'none'")
    online = smoother.online() if mode in ("online", "offline") else None
    arm = tracker.arm
    run = TrackRun(mode=mode)
    tracker.reset()
    if monitor is not None:
        monitor.reset()
    started = time.perf_counter()
    fused = isinstance(tracker, FusedTracker)
    unchecked = set(range(len(getattr(source, "sources", [source]))))
    extra = () if monitor is None else monitor.columns
    # what offline smoothing needs at the end is held whatever ``keep`` says
    hold = keep or mode == "offline"
    resumed = _resume(run, source, output, track_columns(extra, cameras=fused), arm, online,
                      hold, keep, monitor) if resume else None
    if resumed is not None and source.length is not None and \
            resumed.last_frame >= source.length - 1:
        run.complete = True
        run.seconds = time.perf_counter() - started
        return run
    after = -1 if resumed is None else resumed.last_frame
    with _frozen_heap(source.live), TrackWriter(
            output, extra, cameras=fused,
            append_at=None if not resumed else resumed.offset) as writer:
        for n, item in enumerate(item for item in source if item.index > after):
            # a live frame may have waited in its camera's queue: the robot's state it is judged
            # against is the one when it arrived, not when it was taken
            arrived = getattr(item, "arrived", None)
            arrived = time.monotonic() if arrived is None else arrived
            if max_frames is not None and n >= max_frames:
                break
            if isinstance(item, BadFrame):
                if on_bad_frame is not None:
                    on_bad_frame(item)
                points, raw = None, TrackResult(item.status)
            else:
                _check_scales(item, source, unchecked)
                points, raw = tracker.track(item)
                if isinstance(monitor, Monitor):
                    raw = monitor.screen(raw, points)
            stamp = item.timestamp
            result = raw if online is None else filtered(
                raw, online, arm, stamp if np.isfinite(stamp) else None)
            row = {}
            if monitor is not None:
                check = monitor.check(item.index, stamp, result, arrived)
                row = {"status": check.status, "values": check.values}
                if hold:
                    run.checks.append(check)
                if check.event is not None:
                    run.events.append(check.event)
                    if on_event is not None:
                        on_event(check.event)
            writer.write(item.index, stamp, result, **row)
            status = row.get("status") or result.status
            run.counts[status] = run.counts.get(status, 0) + 1
            run.rows += 1
            if hold:
                run.frames.append((item.index, stamp))
                run.raw.append(raw)
            if keep:
                run.online.append(result)
            if on_row is not None:
                on_row(writer.row_dict(item.index, stamp, result, **row))
            if on_frame is not None:
                on_frame(n, item.index, points, result)
            if progress is not None:
                progress(n + 1, (n + 1) / max(time.perf_counter() - started, 1e-9))
            if stop is not None and stop(run):
                break
    run.ended = source.ended
    run.final = run.online
    if mode == "offline" and run.frames:
        stamps = np.array([t for _, t in run.frames], dtype=float)
        run.final = smoothed(run.raw, smoother, arm, stamps if np.isfinite(stamps).all() else None)
        values = [c.values for c in run.checks] or [()] * len(run.final)
        rewrite_track(output, [(i, t, r, v) for (i, t), r, v in zip(run.frames, run.final, values)],
                      () if monitor is None else monitor.columns, cameras=fused)
    run.seconds = time.perf_counter() - started
    return run
