"""Calibration refined over a training run: shape given pose, then pose given shape, until both settle.

A hold calibration (``o3dtrack.calibrate``) fits the arm description's tubes to three still poses;
a real arm is not tubes, so the camera pose it gives is off by the shape's mismatch. A training run
holds hundreds of known poses across the working space. With the camera pose held, the arm's shape
is learned from them (``o3dtrack.shape.ArmShape``); with that shape held, the camera pose that
lays every frame's points on the posed shape is solved by Gauss-Newton (robust weights) over all
frames at once. A pose error cannot hide in the shape: the same camera error moves a link's points
differently in the link's frame at each pose, so a shape learned under a wrong pose is blurred and
the right pose makes the points agree. Each round's shape absorbs part of the pose's error, so the
rounds are judged by how well one shape explains all frames (the spread of the points about it),
and the pose that explains them best is kept.

The table keeps the robot's z on its plane: points of the first frame on the table (z near 0, out of
the arm's reach of the base) add their height to the fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from o3dtrack.errors import O3dTrackError
from o3dtrack.shape import ArmShape, usable_frames


class RefineError(O3dTrackError, ValueError):
    """The training run cannot refine the calibration."""


@dataclass
class Refinement:
    """The refined pose and what it was refined on.

    Attributes
    ----------
    correction : ndarray, shape (4, 4)
        Old robot frame -> refined robot frame: refined cam2robot = correction @ cam2robot.
    shape : ArmShape
        The shape learned under the refined pose.
    rounds : int
        The round whose pose was kept (0: the first calibration's).
    residual : float, metres
        Robust spread (1.4826 x median absolute) of the points' signed distances to that shape.
    history : list of dict
        Each round's update and the spread before it.
    frames, points : int
    """

    correction: np.ndarray
    shape: ArmShape
    rounds: int
    residual: float
    history: list
    frames: int
    points: int


def _apply(T, points):
    return points @ T[:3, :3].T + T[:3, 3]


def _update(delta):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(delta[:3]).as_matrix()
    T[:3, 3] = delta[3:]
    return T


def table_points(cloud, arm, *, band=0.01, reach=0.6, max_points=2000):
    """Points of a frame's full cloud (robot frame) on the table around the arm: within ``band``
    of z = 0, outside the base, within ``reach`` of the base axis."""
    r = np.hypot(cloud[:, 0], cloud[:, 1])
    base = arm.base_radius or 0.0
    near = (np.abs(cloud[:, 2]) < band) & (r > base + 0.02) & (r < reach)
    points = cloud[near]
    if len(points) > max_points:
        points = points[np.linspace(0, len(points) - 1, max_points).astype(int)]
    return points


def refine_pose(arm, clouds, angles, viewpoint, *, table=None, rounds=4, frames=300, max_points=300,
                tolerance_deg=0.01, tolerance_m=2e-5, progress=None):
    """Refine the robot frame of arm clouds against the arm's learned shape.

    Parameters
    ----------
    arm : o3dtrack.robot.ArmModel
    clouds : list of ndarray (n_i, 3), robot frame under the first calibration
        The points the tracker fits (``GraphFitter.link_points``).
    angles : ndarray, shape (n, 3), radians, NaN where the log has no state
    viewpoint : ndarray, shape (3,)
        The camera's position, same frame.
    table : ndarray (m, 3) or None
        Table points, same frame (:func:`table_points`).
    rounds : int
        At most this many shape-then-pose rounds.
    frames, max_points : int
        Frames used (spread over the run) and points per frame.
    progress : callable(round, rotation_deg, translation_mm, correction) or None

    Returns
    -------
    Refinement
    """
    angles = np.asarray(angles, float)
    usable, pick, picked = usable_frames(clouds, angles, frames, max_points)
    if usable < 10:
        raise RefineError(f"only {usable} training frames show the arm with a robot state; "
                          "refining needs the training run with its robot log")
    sets = [(c, angles[i]) for i, c in zip(pick, picked)]
    n_arm = sum(len(c) for c, _ in sets)
    table = np.empty((0, 3)) if table is None else np.asarray(table, float)
    table_weight = 0.5 * np.sqrt(n_arm / max(len(table), 1))
    C, history, best = np.eye(4), [], None
    for round_ in range(rounds + 1):
        moved = [_apply(C, c) for c, _ in sets]
        shape = ArmShape.learn(arm, moved, np.array([a for _, a in sets]),
                               _apply(C, np.asarray(viewpoint, float)[None])[0], frames=len(sets),
                               max_points=max_points)
        step, spread = np.eye(4), None
        for _ in range(6):  # Gauss-Newton on the pose, the shape held
            rows, res = [], []
            for points, (_, a) in zip(moved, sets):
                p = _apply(step, points)
                d, g = shape.point_gradient(p, a)
                rows.append(np.hstack([np.cross(p, g), g]))
                res.append(d)
            J, r = np.concatenate(rows), np.concatenate(res)
            residual = float(1.4826 * np.median(np.abs(r)))
            if spread is None:
                # how well one shape explains every frame under this pose: the measure the
                # rounds are judged by (each round's shape absorbs some of the pose's error,
                # so the rounds need not keep improving, and the sharpest pose is kept)
                spread = residual
                if best is None or spread < best[0]:
                    best = (spread, C, shape, round_)
                if round_ == rounds:
                    break
            # Tukey's biweight at the residuals' own robust scale: the mask's strays (background
            # beside the arm's outline, a shadow) sit off the surface on the same side in every
            # frame, and any weight left to them would pull the pose toward them
            c = 4.685 * max(residual, 1e-4)
            w = np.where(np.abs(r) < c, (1 - (r / c) ** 2) ** 2, 0.0)
            if len(table):
                z = _apply(step, table)
                zrow = np.zeros((len(table), 6))
                zrow[:, 0], zrow[:, 1], zrow[:, 5] = z[:, 1], -z[:, 0], 1.0
                J = np.vstack([J, table_weight * zrow])
                r = np.concatenate([r, table_weight * z[:, 2]])
                w = np.concatenate([w, np.ones(len(table))])
            A = J.T @ (w[:, None] * J) + 1e-9 * np.eye(6)
            delta = -np.linalg.solve(A, J.T @ (w * r))
            step = _update(delta) @ step
            if np.linalg.norm(delta[:3]) < 1e-6 and np.linalg.norm(delta[3:]) < 1e-6:
                break
        if round_ == rounds:
            break
        C = step @ C
        rot = float(np.degrees(np.linalg.norm(Rotation.from_matrix(step[:3, :3]).as_rotvec())))
        move = float(np.linalg.norm(step[:3, 3]))
        history.append({"rotation_deg": round(rot, 4), "translation_mm": round(move * 1000, 3),
                        "spread_mm": round(spread * 1000, 3)})
        if progress is not None:
            progress(round_ + 1, rot, move * 1000, C)
        if rot < tolerance_deg and move < tolerance_m:
            break
    spread, C, shape, kept = best
    return Refinement(C, shape, kept, spread, history, len(sets), n_arm)
