"""Arm motions for the simulator: a grid over the joint angles, squares drawn by the tool, a
wander between random poses, a hold.

Each motion is a sequence of moves between knots, as a robot program issues them: every move
starts and ends at rest with a cosine velocity profile, so the log's 5 Hz samples follow it closely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o3dtrack.errors import JointLimitError

GRID_FRAMES, SQUARES_FRAMES, HOLD_FRAMES = 4240, 980, 30  # hold: per pose
WANDER_FRAMES = 1200


@dataclass
class Trajectory:
    """Knots joined by eased moves.

    Attributes
    ----------
    knots : ndarray, shape (k, 3)
        Joint angles (radians) if ``space`` is 'joint', tool positions (metres) if 'tool'.
    times : ndarray, shape (k,), seconds, starting at 0
    space : {'joint', 'tool'}
    arm : o3dtrack.arm.model.ArmModel
    """

    knots: np.ndarray
    times: np.ndarray
    space: str
    arm: object

    @property
    def duration(self):
        return float(self.times[-1])

    def angles_at(self, t):
        """Joint angles, shape (n, 3) radians, at times ``t`` (n,) seconds (clamped to the span)."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        span = self.times[i + 1] - self.times[i]
        s = np.where(span > 0, (t - self.times[i]) / np.where(span > 0, span, 1), 0.0)
        s = (1 - np.cos(np.pi * s)) / 2
        points = self.knots[i] + s[:, None] * (self.knots[i + 1] - self.knots[i])
        return self.arm.angles_from_tool(points) if self.space == "tool" else points


def _timed(knots, duration, floor):
    """Knot times: each move lasts in proportion to its length (at least ``floor`` of it)."""
    lengths = np.linalg.norm(np.diff(knots, axis=0), axis=1)
    weights = np.maximum(lengths, floor)
    return np.concatenate([[0.0], np.cumsum(weights)]) * duration / weights.sum()


def _checked(trajectory, samples=2000):
    angles = trajectory.angles_at(np.linspace(0, trajectory.duration, samples))
    trajectory.arm.check_angles(angles)
    nodes = trajectory.arm.nodes_from_angles(angles)
    if np.any(nodes[:, 2:, 2] < 0.01):
        raise JointLimitError("trajectory takes the arm below the table")
    return trajectory


def grid(arm, duration, *, base_deg=np.arange(20, 161, 20), lower_deg=np.linspace(10, 134, 7),
         fore_deg=np.arange(0, 91, 18), clearance=0.02):
    """A serpentine sweep over a grid of (B, L, R), skipping states out of limits or near the table.

    Parameters
    ----------
    arm : ArmModel
    duration : float, seconds
    clearance : float, metres
        Least height of the elbow, wrist and tool above the table.
    """
    knots = []
    for i, b in enumerate(base_deg):
        lowers = lower_deg if i % 2 == 0 else lower_deg[::-1]
        for j, l in enumerate(lowers):
            fores = fore_deg if (i * len(lower_deg) + j) % 2 == 0 else fore_deg[::-1]
            for r in fores:
                a = np.radians([b, l, r])
                if arm.within_limits(a) and arm.nodes_from_angles(a)[2:, 2].min() > clearance:
                    knots.append(a)
    knots = np.asarray(knots)
    return _checked(Trajectory(knots, _timed(knots, duration, np.radians(5)), "joint", arm))


def squares(arm, duration, *, toward_deg=60.0):
    """The tool draws squares (sides 80-120 mm), two of them with the arm pointing at ``toward_deg``.

    One square lies in the vertical plane through the base axis at azimuth B = ``toward_deg``, so
    for its whole length the arm points straight at a camera standing in that direction.
    """
    corners = ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))

    def axes(b_deg):
        theta = np.radians(b_deg - 90)
        return np.array([np.cos(theta), np.sin(theta), 0.0]), np.array([-np.sin(theta), np.cos(theta), 0.0])

    def horizontal(b_deg, radius, z, side):
        radial, across = axes(b_deg)
        centre = radius * radial + np.array([0.0, 0.0, z])
        return [centre + side / 2 * (a * radial + b * across) for a, b in corners]

    def vertical(b_deg, radius, z, side):
        radial, _ = axes(b_deg)
        centre = radius * radial + np.array([0.0, 0.0, z])
        return [centre + side / 2 * (a * radial + b * np.array([0.0, 0.0, 1.0])) for a, b in corners]

    rest = arm.tool_from_angles(np.radians([90.0, 60.0, 30.0]))
    knots = [rest]
    knots += horizontal(45.0, 0.22, 0.06, 0.10)
    knots += horizontal(90.0, 0.24, 0.10, 0.12)
    knots += vertical(toward_deg, 0.23, 0.10, 0.12)
    knots += horizontal(toward_deg, 0.23, 0.04, 0.10)
    knots += horizontal(145.0, 0.20, 0.13, 0.08)
    knots.append(rest)
    knots = np.asarray(knots)
    return _checked(Trajectory(knots, _timed(knots, duration, 0.03), "tool", arm))


def wander(arm, duration, *, seed=0, speed_deg=30.0, rest_s=(0.0, 1.5), clearance=0.02,
           base_deg=(20.0, 160.0), lower_deg=(10.0, 134.0), fore_deg=(0.0, 90.0)):
    """Moves between random poses of the working area (drawn from ``seed``), each at about
    ``speed_deg`` per second in its largest joint, with a rest of a random length in
    ``rest_s`` (seconds) after each: motion no run the models were trained on holds.

    The poses are drawn within the grid's ranges of B, L and R (degrees), inside the arm's
    limits and with the elbow, wrist and tool ``clearance`` (metres) above the table.
    """
    rng = np.random.default_rng(seed)
    low, high = np.radians([base_deg[0], lower_deg[0], fore_deg[0]]), \
        np.radians([base_deg[1], lower_deg[1], fore_deg[1]])

    def pose():
        for _ in range(1000):
            a = rng.uniform(low, high)
            if arm.within_limits(a) and arm.nodes_from_angles(a)[2:, 2].min() > clearance:
                return a
        raise JointLimitError("no pose within the arm's limits above the table in the ranges")

    knots, times = [np.radians([90.0, 60.0, 30.0])], [0.0]
    while times[-1] < duration:
        target = pose()
        move = max(np.degrees(np.abs(target - knots[-1]).max()) / speed_deg, 0.5)
        rest = rng.uniform(*rest_s)
        knots += [target, target]
        times += [times[-1] + move, times[-1] + move + rest]
    return _checked(Trajectory(np.asarray(knots), np.asarray(times), "joint", arm))


def hold(arm, duration, poses_deg):
    """The arm at rest in each pose (B, L, R degrees) in turn, for calibration.

    With several poses, each is held for an equal share of the run and the arm moves between
    them in half that time.
    """
    poses = arm.check_angles(np.radians(np.atleast_2d(np.asarray(poses_deg, dtype=float))))
    n = len(poses)
    still = duration / (n + (n - 1) / 2)
    knots = np.repeat(poses, 2, axis=0)
    times = np.concatenate([[k * 1.5 * still, k * 1.5 * still + still] for k in range(n)])
    return _checked(Trajectory(knots, times, "joint", arm))
