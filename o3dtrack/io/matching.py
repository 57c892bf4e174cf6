"""Several sources' frames matched in time: each step of the first source with every other
source's frame nearest it, within a tolerance (default: half the first source's frame
interval). A source that ends or has no frame near a time leaves the others running."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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

    def close(self):
        for source in self.sources:
            source.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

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


def source_for(sources):
    """The one source, or several sources' frames matched in time (:class:`MatchedSources`)."""
    sources = list(sources)
    return sources[0] if len(sources) == 1 else MatchedSources(sources)


def recording_steps(recordings, indices=None, *, mask=False):
    """The time steps of one run's recordings (its cameras), read one at a time: the first
    recording's frames, or with several a FusedItem each, the others' frames nearest in time
    (:func:`match_times`; None where a camera has none near). ``indices``: the first
    recording's frames to give (default: all); ``mask``: read the frames' true masks too."""
    first = recordings[0]
    picks = [match_times(first.timestamps, r.timestamps) for r in recordings[1:]]
    for i in range(len(first)) if indices is None else indices:
        frame = first.frame(i, mask=mask)
        if not picks:
            yield frame
            continue
        others = [None if p[i] < 0 else r.frame(int(p[i]), mask=mask)
                  for r, p in zip(recordings[1:], picks)]
        yield FusedItem(frame.index, frame.timestamp, [frame, *others])
