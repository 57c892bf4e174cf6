"""One frame's estimate, as the trackers give it and the output CSV stores it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class TrackResult:
    """One frame's estimate: angles (3,) radians, tool (3,) metres, or a status other than 'ok';
    ``cameras`` names the cameras whose clouds it fused ('+'-joined), where it fused several;
    ``filter_step`` is the online filter's step that gave it (``o3dtrack.estimators.smoothing.FilterStep``;
    None for an estimate not filtered), which the monitor puts the robot's state through, and
    ``observed`` the estimate the filter was given."""

    status: str
    angles: np.ndarray | None = None
    tool: np.ndarray | None = None
    residual: float | None = None
    cameras: str | None = None
    filter_step: object = field(default=None, compare=False, repr=False)
    #: The estimate (3,) radians before the filter, where ``angles`` is the filter's output.
    observed: np.ndarray | None = field(default=None, compare=False, repr=False)

    @classmethod
    def from_angles(cls, angles, arm, residual=None):
        """An 'ok' result of estimated angles (3,), radians: clipped to the arm's limits, with
        the tool position they give."""
        angles = np.clip(angles, arm.limits[:, 0], arm.limits[:, 1])
        return cls("ok", angles, arm.tool_from_angles(angles), residual)
