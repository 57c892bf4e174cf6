"""Calibration refined over a training run: the camera pose that makes the arm agree with itself.

A hold calibration (``o3dtrack.vision.calibration``) fits the arm description's tubes to three still poses;
a real arm is not tubes, so the camera pose it gives is off by the shape's mismatch. A training run
holds hundreds of known poses across the working space. Carried into a link's own frame with the
robot log's angles, every frame's points of that link land on the same surface only when the camera
pose is right: a pose error moves them differently at each pose (a turn about the base axis, for
one, shifts a point sideways in proportion to its distance from the axis, which changes with the
joints). The refinement finds the pose that makes the frames agree, and never needs the shape:

1. learn the shape under the current pose (``o3dtrack.arm.shape.ArmShape``), only to know which link
   each point is on and where the link's surface roughly runs: a set of short columns, each a
   surface sample and its normal;
2. give each point the column its camera ray crosses (the D435's noise runs along the ray, so the
   ray, not the nearest sample, says which part of the surface a noisy point saw);
3. the residual of a point is its height along the column's normal less the mean height of all the
   frames' points in that column, and the Gauss-Newton step moves the camera pose with both: the
   point by its own frame's link pose, the mean by the others'. A shape learned and then held would
   absorb most of the pose's error (it would be the blurred mean); the columns cannot, because
   every frame's points keep their place in them whatever their height.

The table keeps the robot's z on its plane: points of the first frame on the table (z near 0, out of
the arm's reach of the base) add their height to the fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from o3dtrack.arm.kernels import ray_columns
from o3dtrack.arm.shape import ArmShape, usable_frames
from o3dtrack.errors import RefineError
from o3dtrack.vision.calibration import Calibration
from o3dtrack.vision.camera import Camera
from o3dtrack.vision.cloud import arm_cloud, check_transform, depth_noise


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
        Rounds run (each learns the shape again and takes Gauss-Newton steps).
    residual : float, metres
        Robust spread (1.4826 x median absolute) of the points' heights about their columns'
        means, at the last step: how well the frames agree.
    history : list of dict
        Each round's update and the spread at its last step.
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


def _pose_rows(p, R):
    """d(link-frame point)/d(pose update) for robot-frame points p (n, 3) and their links'
    rotations R (n, 3, 3): R^T [-[p]x | I], shape (n, 3, 6)."""
    z = np.zeros(len(p))
    skew = np.stack([np.stack([z, p[:, 2], -p[:, 1]], -1),
                     np.stack([-p[:, 2], z, p[:, 0]], -1),
                     np.stack([p[:, 1], -p[:, 0], z], -1)], axis=1)  # -[p]x
    full = np.concatenate([skew, np.broadcast_to(np.eye(3), (len(p), 3, 3))], axis=2)
    return np.einsum("nji,njk->nik", R, full)


#: Half-length of a column along its normal: the largest gap a first calibration leaves between a
#: point and the surface it belongs to (2 degrees at 0.3 m). A shorter column would keep only the
#: points that already agree with the current pose.
COLUMN_LENGTH = 0.01
#: Columns are the learned surface thinned to one sample per cell of this many voxels; a point
#: belongs to a column whose axis its ray passes within 3/4 of a cell.
COLUMN_CELL = 2
#: Rays more grazing than this to a column's surface cross it too far from where they hit it.
MIN_INCIDENCE = 0.3
#: Columns a point's ray is tried against: the nearest to where it meets the surface.
CANDIDATES = 16


def _columns(shape):
    """Per link: column centres (m, 3) and normals (m, 3), link frame, and a KD-tree of them."""
    cell = COLUMN_CELL * shape.voxel
    columns = []
    for surface, normal in zip(shape.surfaces, shape.normals):
        _, first = np.unique(np.floor(surface / cell).astype(np.int64), axis=0, return_index=True)
        columns.append((surface[first], normal[first], cKDTree(surface[first])))
    return columns


def _column_rows(columns, cell, sets, frames, link, viewpoint, C):
    """Each usable point's column (global index), its height along the column's normal, and the
    height's derivative by the pose update (n, 6). ``frames``: each set's link frames."""
    offsets = np.concatenate([[0], np.cumsum([len(c[0]) for c in columns])[:-1]])
    ids, heights, rows = [], [], []
    for (points, _), pose, links in zip(sets, frames, link):
        p = _apply(C, points)
        view = viewpoint - p
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        for k, (centre, normal, tree) in enumerate(columns):
            sel = links == k
            if not sel.any():
                continue
            R, o = pose[k, :3, :3], pose[k, :3, 3]
            local, ray = (p[sel] - o) @ R, view[sel] @ R
            # the candidates are the columns near where the ray meets the surface, not near the
            # point, which the depth noise has moved along the ray: the nearest columns to the
            # point would depend on its noise, and the choice would bias the heights. A first
            # pass finds the surface from the point, the second looks around the hit
            near = local
            for _ in range(2):
                dist, idx = tree.query(near, k=CANDIDATES, distance_upper_bound=COLUMN_LENGTH + cell)
                best, lateral, near = ray_columns(local, ray, centre, normal, idx,
                                                  np.isfinite(dist), MIN_INCIDENCE, COLUMN_LENGTH)
            take = lateral < (0.75 * cell) ** 2
            if not take.any():
                continue
            column = best[take]
            n = normal[column]
            ids.append(offsets[k] + column)
            heights.append(np.einsum("nj,nj->n", n, local[take]))
            rows.append(np.einsum("nj,njk->nk", n, _pose_rows(p[sel][take], np.broadcast_to(
                R, (int(take.sum()), 3, 3)))))
    if not ids:
        return np.empty(0, int), np.empty(0), np.empty((0, 6))
    return np.concatenate(ids), np.concatenate(heights), np.concatenate(rows)


def refine_pose(arm, clouds, angles, viewpoint, *, table=None, rounds=12, steps=4, frames=300,
                max_points=300, tolerance_deg=0.005, tolerance_m=1e-5, progress=None):
    """Refine the robot frame of arm clouds so that every frame's points of each link agree.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    clouds : list of ndarray (n_i, 3), robot frame under the first calibration
        The points the tracker fits (``ArmModel.link_points``).
    angles : ndarray, shape (n, 3), radians, NaN where the log has no state
    viewpoint : ndarray, shape (3,)
        The camera's position, same frame.
    table : ndarray (m, 3) or None
        Table points, same frame (:func:`table_points`).
    rounds : int
        Times the shape is learned again (under the pose refined so far) to reassign the points
        to links and columns.
    steps : int
        Gauss-Newton steps per round.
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
    viewpoint = np.asarray(viewpoint, float)
    frames = [arm.link_frames(a) for _, a in sets]  # the log's poses: fixed throughout
    C, history, spread, run = np.eye(4), [], float("nan"), 0

    def learn(C):
        moved = [_apply(C, c) for c, _ in sets]
        return moved, ArmShape.learn(arm, moved, np.array([a for _, a in sets]),
                                     _apply(C, viewpoint[None])[0], frames=len(sets),
                                     max_points=max_points)

    for round_ in range(rounds):
        moved, shape = learn(C)
        link = [shape.nearest_link(p, f) for p, f in zip(moved, frames)]
        columns = _columns(shape)
        cell = COLUMN_CELL * shape.voxel
        start = C.copy()
        for _ in range(steps):
            column, height, J = _column_rows(columns, cell, sets, frames, link,
                                             _apply(C, viewpoint[None])[0], C)
            if len(column) < 100:
                raise RefineError("too few of the arm's points agree on a surface to refine the "
                                  "calibration; is the training run of this camera?")
            # column-centred heights and derivatives, Tukey's biweight at their own robust scale
            # (the mask's strays sit off the surface, and any weight left to them pulls the pose)
            w = np.ones(len(height))
            m = int(column.max()) + 1
            for _ in range(3):
                total = np.maximum(np.bincount(column, w, minlength=m), 1e-12)
                r = height - (np.bincount(column, w * height, minlength=m) / total)[column]
                spread = float(1.4826 * np.median(np.abs(r)))
                c = 4.685 * max(spread, 1e-4)
                w = np.where(np.abs(r) < c, (1 - (r / c) ** 2) ** 2, 0.0)
            w *= (np.bincount(column, minlength=m) >= 5)[column]  # a column many frames share
            total = np.maximum(np.bincount(column, w, minlength=m), 1e-12)
            mean_J = np.stack([np.bincount(column, w * J[:, j], minlength=m) for j in range(6)],
                              axis=1) / total[:, None]
            J = J - mean_J[column]
            if len(table):
                z = _apply(C, table)
                zrow = np.zeros((len(table), 6))
                zrow[:, 0], zrow[:, 1], zrow[:, 5] = z[:, 1], -z[:, 0], 1.0
                J = np.vstack([J, table_weight * zrow])
                r = np.concatenate([r, table_weight * z[:, 2]])
                w = np.concatenate([w, np.ones(len(table))])
            A = J.T @ (w[:, None] * J) + 1e-12 * np.eye(6)
            delta = -np.linalg.solve(A, J.T @ (w * r))
            C = _update(delta) @ C
        step = C @ np.linalg.inv(start)
        rot = float(np.degrees(np.linalg.norm(Rotation.from_matrix(step[:3, :3]).as_rotvec())))
        move = float(np.linalg.norm(step[:3, 3]))
        history.append({"rotation_deg": round(rot, 4), "translation_mm": round(move * 1000, 3),
                        "spread_mm": round(spread * 1000, 3)})
        run = round_ + 1
        if progress is not None:
            progress(round_ + 1, rot, move * 1000, C)
        if rot < tolerance_deg and move < tolerance_m:
            break
    _, shape = learn(C)
    return Refinement(C, shape, run, spread, history, len(sets), n_arm)


#: Training frames the refinement reads (spread over the run) and points per frame it fits.
REFINE_FRAMES, REFINE_POINTS = 300, 300


def refine_calibration(calib_path, recording, arm, *, output=None, frames=REFINE_FRAMES,
                       progress=None, log=None):
    """Refine a calibration over a training run (``o3dtrack.vision.refine``) and write it.

    Parameters
    ----------
    calib_path : str or Path
        A calibration with its background subtractor beside it.
    recording : o3dtrack.io.recording.Recording
        The training run of the same camera, with its robot log.
    output : str or Path, optional
        Where to write the refined calibration (default: over ``calib_path``).
    frames : int
        Training frames used, spread over the run.
    progress : callable(done, total) or None
        Called as the frames are read.

    Returns
    -------
    (Calibration, o3dtrack.vision.refine.Refinement)

    Raises
    ------
    o3dtrack.errors.RefineError
        When the run has too few frames with the arm and a robot state.
    """
    import shutil
    from pathlib import Path

    calib = Calibration.load(calib_path)
    camera = Camera.load(calib_path, arm)
    truth, _ = recording.state_at()
    known = np.flatnonzero(np.isfinite(truth).all(axis=1))
    if len(known) < 10:
        raise RefineError(f"{recording.path}: only {len(known)} frames within the robot log; "
                          "refining needs the training run with its robot_state.csv")
    index = known[np.linspace(0, len(known) - 1, min(frames, len(known))).astype(int)]
    clouds = []
    for k, i in enumerate(index):
        clouds.append(arm.link_points(camera.cloud(recording.frame(i, mask=False, color=False))))
        if progress is not None:
            progress(k + 1, len(index))
    first = recording.frame(int(index[0]), mask=False, color=False)
    table = table_points(arm_cloud(first, first.depth > 0, camera.cam2robot, flying=False), arm)
    if log is not None:
        log(f"refining over {len(index)} frames of {recording.path} ...")
    result = refine_pose(arm, clouds, np.radians(truth[index]), camera.cam2robot[:3, 3],
                         table=table, frames=len(index), max_points=REFINE_POINTS)
    refined = result.correction @ camera.cam2robot
    U, _, Vt = np.linalg.svd(refined[:3, :3])  # a calibration file's rotation is orthonormal to 1e-9
    refined[:3, :3] = U @ Vt
    check_transform(refined)
    depth = np.median(np.concatenate([(c - refined[:3, 3]) @ refined[:3, :3] for c in clouds
                                      if len(c)])[:, 2])
    noise = depth_noise(depth, float(recording.K[0, 0]))
    calib.cam2robot = refined
    calib.details["refined"] = {
        "recording": str(recording.path), "frames": result.frames, "points": result.points,
        "rounds_run": result.rounds, "spread_mm": round(result.residual * 1000, 3),
        "depth_noise_mm": round(noise * 1000, 3), "shape_noise_mm": round(result.shape.noise * 1000, 3),
        "rounds": result.history}
    output = Path(calib_path) if output is None else Path(output)
    if calib.background is not None and output.parent.resolve() != Path(calib_path).parent.resolve():
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(calib.background_path(), output.parent / calib.background)
    calib.save(output)
    return calib, result
