"""Camera calibration: fit the arm's skeleton in a known pose to the cloud, and solve cam2robot.

The robot frame has its origin on the table plane at the base axis, z up. A calibration
takes one or more recordings of the arm held still in known poses and:

1. averages each recording's depth over its frames (the per-pixel median), which brings the D435
   noise down by about the square root of the frame count;
2. finds the table plane (RANSAC, then least squares);
3. segments the arm: with a fitted background subtractor, or by geometry (everything clearly
   above the table, split into clusters, each tried);
4. fits the rigid transform that lays the skeleton graph (posed by the kinematics) inside the arm's
   points, each link as a tube of unknown radius, the table points on z = 0 (robust least squares
   from several starting headings).

The result is checked: a fit whose residual exceeds ``max_residual`` (the arm not visible, or the
pose given is not the pose held) raises :class:`CalibrationError` with the residual.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from o3dtrack.arm.model import EDGES, segment_distances
from o3dtrack.errors import CalibrationError
from o3dtrack.io.recording import Recording, evenly_spaced
from o3dtrack.vision.background import ArmMask, KMeansBackground
from o3dtrack.vision.cloud import check_transform, depth_noise, drop_flying_pixels, points_from_depth


@dataclass
class Calibration:
    """The contents of ``calib/<camera>.json``, in library units (the file's fields are on the
    docs' file formats page, ``docs/formats.md``).

    Attributes
    ----------
    camera : str
    cam2robot : ndarray, shape (4, 4), metres
    reference_pose_deg : list of [B, L, R]
        The pose(s) held, degrees.
    residual_mm : float
        RMS distance of the arm's points from the fitted link surfaces.
    intrinsic : dict
        The recording's intrinsic.json entries.
    background : str or None
        File name of the camera's background subtractor, beside the calibration file.
    details : dict
        Points, frames, link radii, segmentation method.
    path : Path or None
        The file it was loaded from or saved to (not stored in it).
    """

    camera: str
    cam2robot: np.ndarray
    reference_pose_deg: list
    residual_mm: float
    intrinsic: dict
    background: str | None = None
    details: dict = field(default_factory=dict)
    path: Path | None = field(default=None, compare=False, repr=False)

    def save(self, path, background=None):
        """Write the calibration file, and ``background`` (a fitted subtractor with ``save``), if
        given, beside it as ``<stem>.background.npz``, where :meth:`background_path` finds it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if background is not None:
            self.background = f"{path.stem}.background.npz"
            background.save(path.parent / self.background)
        data = {k: v for k, v in asdict(self).items() if k != "path"}
        data["cam2robot"] = np.asarray(self.cam2robot).tolist()
        path.write_text(json.dumps(data, indent=2) + "\n")
        self.path = path
        return path

    @classmethod
    def load(cls, path):
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            T = check_transform(data["cam2robot"])
            return cls(camera=data["camera"], cam2robot=T,
                       reference_pose_deg=data["reference_pose_deg"],
                       residual_mm=float(data["residual_mm"]), intrinsic=data["intrinsic"],
                       background=data.get("background"), details=data.get("details", {}),
                       path=path)
        except FileNotFoundError:
            raise CalibrationError(f"{path}: calibration file not found") from None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CalibrationError(f"{path}: invalid calibration file ({exc})") from None

    def background_path(self):
        """Path of the stored background subtractor, or None."""
        if self.background is None or self.path is None:
            return None
        return self.path.parent / self.background


@dataclass
class View:
    """One still pose seen by the camera: its averaged depth and the pose held (radians)."""

    depth: np.ndarray
    mask: np.ndarray | None
    angles: np.ndarray
    K: np.ndarray
    depth_scale: float
    frames: int
    held: bool = True  # False: a single frame of a training run, the arm moving


def still_segments(recording, *, tolerance_deg=0.05, min_frames=3):
    """Runs of frames in which the robot log shows the arm still.

    Returns
    -------
    list of (indices, angles)
        Frame indices of each run and the pose held, (3,) degrees (the median of the log).
    """
    angles, inside = recording.state_at()
    if len(angles) < min_frames:
        return []
    step = np.abs(np.diff(angles, axis=0)).max(axis=1)
    quiet = np.isfinite(step) & (step < tolerance_deg)  # quiet[i]: frame i to i + 1
    # still: quiet toward both neighbours (the one neighbour at either end)
    still = np.concatenate([[True], quiet]) & np.concatenate([quiet, [True]]) & inside
    runs, start = [], None
    for i, s in enumerate(np.append(still, False)):
        if s and start is None:
            start = i
        elif not s and start is not None:
            if i - start >= min_frames:
                index = np.arange(start, i)
                runs.append((index, np.median(angles[index], axis=0)))
            start = None
    return runs


def still_view(recording, angles, *, frames=30, background=None, indices=None):
    """Average frames of the arm held still into one depth image (median of valid samples).

    Parameters
    ----------
    recording : o3dtrack.io.recording.Recording
    angles : ndarray, shape (3,), radians
    frames : int
        At most this many frames, spread over ``indices``.
    background : fitted background subtractor, optional
        Its mask is voted over the frames (a pixel is arm if it is in at least half of them).
    indices : array of int, optional
        Frames in which the arm holds ``angles`` (default: all).
    """
    indices = np.arange(len(recording)) if indices is None else np.asarray(indices)
    if len(indices) == 0:
        raise CalibrationError(f"{recording.path}: no frames")
    index = indices[evenly_spaced(len(indices), frames)]
    depths, votes = [], None
    for i in index:
        frame = recording.frame(i, mask=False, color=False)
        depths.append(frame.depth)
        if background is not None:
            m = background.predict(frame).astype(np.uint16)
            votes = m if votes is None else votes + m
    stack = np.stack(depths).astype(np.float32)
    stack[stack == 0] = np.nan
    enough = np.isfinite(stack).mean(axis=0) >= 0.5
    median = np.full(stack.shape[1:], np.nan, np.float32)
    median[enough] = np.nanmedian(stack[:, enough], axis=0)
    depth = np.where(enough & np.isfinite(median), np.rint(median), 0).astype(np.uint16)
    mask = None if votes is None else votes * 2 >= len(index)
    return View(depth, mask, np.asarray(angles, float), recording.K,
                recording.depth_scale, len(index))


# ---------------------------------------------------------------------- geometry helpers
def table_plane(points, camera_up=np.array([0.0, -1.0, 0.0]), threshold=0.008, tries=4):
    """The table: the largest RANSAC plane facing the camera's up direction.

    Parameters
    ----------
    points : ndarray, shape (n, 3), camera frame, metres

    Returns
    -------
    normal : ndarray, shape (3,), unit, pointing from the table toward the camera
    offset : float, the plane is ``normal . x + offset = 0``
    inliers : ndarray of int
    """
    remaining = np.arange(len(points))
    rng = np.random.default_rng(0)  # RANSAC: same input, same plane
    for _ in range(tries):
        if len(remaining) < 100:
            break
        normal, offset, inl = _ransac_plane(points[remaining], threshold, 300, rng)
        if offset < 0:  # the camera (origin) on the positive side
            normal, offset = -normal, -offset
        inl = remaining[inl]
        if normal @ camera_up > 0.5:
            # refine: least squares on the points near the plane
            near = inl[np.abs(points[inl] @ normal + offset) < threshold]
            centre = points[near].mean(axis=0)
            normal = np.linalg.eigh(np.cov((points[near] - centre).T))[1][:, 0]
            if normal @ centre > 0:
                normal = -normal
            return normal, float(-normal @ centre), near
        remaining = np.setdiff1d(remaining, inl)
    raise CalibrationError("no table plane found below the camera (is the table in view?)")


def _ransac_plane(points, threshold, iterations, rng, batch=100):
    """The plane with most points within ``threshold``: (unit normal, offset, inlier indices).

    Seeded and single-threaded, so the same points always give the same plane (Open3D's
    ``segment_plane`` runs its trials in parallel threads, and its result varies run to run).
    """
    best, best_count = None, -1
    sample = points if len(points) <= 20000 else points[rng.choice(len(points), 20000, replace=False)]
    for _ in range(0, iterations, batch):
        tri = sample[rng.integers(0, len(sample), (batch, 3))]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(n, axis=1)
        ok = length > 1e-12
        n, tri = n[ok] / length[ok, None], tri[ok]
        d = -np.einsum("ij,ij->i", n, tri[:, 0])
        counts = (np.abs(sample @ n.T + d) < threshold).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = (n[k], d[k]), counts[k]
    normal, offset = best
    inliers = np.flatnonzero(np.abs(points @ normal + offset) < threshold)
    return normal, float(offset), inliers


def _transform(params):
    params = params[:6]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(params[:3]).as_matrix()
    T[:3, 3] = params[3:6]
    return T


# ---------------------------------------------------------------------- the fit
@dataclass
class SkeletonFit:
    cam2robot: np.ndarray
    radii: np.ndarray
    residual: float
    coverage: float
    inlier_fraction: float
    tool_gap: float

    @property
    def score(self):
        """Lower is better: the points' residual plus how far the links are from any point."""
        return self.residual + self.coverage


#: The fit uses the middle of the two long links only: there a link is close to a tube around its
#: edge, while joints (the shoulder block), the base and the end effector have shapes of their own.
FIT_EDGES = (1, 2)
FIT_SPAN = (0.35, 0.8)
#: Other points only need to lie within this of some edge.
LOOSE_RADIUS = 0.06


def fit_skeleton(arm, clouds, table, *, f_scale=0.004, headings=8, max_points=1500,
                 samples_per_edge=8, effector_views=1.0, rng=None):
    """Solve cam2robot from arm clouds in known poses and table points.

    The cost is two-sided, as the tracker's: each point's distance to the nearest link, less that
    link's radius; and, from points spread along each link, the distance to the nearest cloud
    point, less the radius (so that the skeleton cannot hide links where there are no points).
    Table points add their height above z = 0.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    clouds : list of (points (n, 3) camera frame, angles (3,) radians)
    table : tuple (normal, offset, points (m, 3)) from :func:`table_plane`, camera frame
    effector_views : float
        Share of the views whose end effector must lie on the arm: all of a few held poses, half
        of a training run's frames (in some of which the camera does not see it at all).

    Returns
    -------
    SkeletonFit
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0) if rng is None else rng
    normal, offset, table_points = table
    along = np.linspace(FIT_SPAN[0], FIT_SPAN[1], samples_per_edge)
    sets = []
    for points, angles in clouds:
        if len(points) > max_points:
            points = points[rng.choice(len(points), max_points, replace=False)]
        nodes = arm.nodes_from_angles(angles)
        a, b = nodes[EDGES[list(FIT_EDGES), 0]], nodes[EDGES[list(FIT_EDGES), 1]]
        samples = (a[:, None] + along[None, :, None] * (b - a)[:, None]).reshape(-1, 3)
        sample_edge = np.repeat(FIT_EDGES, samples_per_edge)
        sets.append((points, nodes, cKDTree(points), samples, sample_edge))
    if len(table_points) > max_points:
        table_points = table_points[rng.choice(len(table_points), max_points, replace=False)]
    n_arm = sum(len(p[0]) for p in sets)
    n_samples = sum(len(p[3]) for p in sets)
    table_weight = 0.5 * np.sqrt(n_arm / max(len(table_points), 1))
    cover_weight = 0.5 * np.sqrt(n_arm / n_samples)

    def parts(x):
        T = _transform(x)
        radii = arm.link_radii.copy()
        radii[list(FIT_EDGES)] = x[6:]
        arm_r, cover_r, fitted = [], [], []
        for points, nodes, tree, samples, sample_edge in sets:
            q = points @ T[:3, :3].T + T[:3, 3]
            d, edge, t = segment_distances(q, nodes)
            used = np.isin(edge, FIT_EDGES) & (t >= FIT_SPAN[0]) & (t <= FIT_SPAN[1])
            arm_r.append(np.where(used, d - radii[edge], np.maximum(d - LOOSE_RADIUS, 0.0)))
            fitted.append(used)
            in_camera = (samples - T[:3, 3]) @ T[:3, :3]
            cover_r.append(tree.query(in_camera)[0] - radii[sample_edge])
        z = table_points @ T[2, :3] + T[2, 3]
        return np.concatenate(arm_r), np.concatenate(cover_r), z, np.concatenate(fitted)

    def residuals(x):
        arm_r, cover_r, z, _ = parts(x)
        return np.concatenate([arm_r, cover_weight * cover_r, table_weight * z])

    # start: robot z along the table normal, origin under the arm's points, heading searched
    all_points = np.concatenate([p[0] for p in sets])
    base = all_points.mean(axis=0)
    base = base - (normal @ base + offset) * normal
    z_axis = normal
    ref = np.cross(z_axis, [1.0, 0.0, 0.0]) if abs(z_axis[0]) < 0.9 else np.cross(z_axis, [0, 1.0, 0])
    ref /= np.linalg.norm(ref)
    skeleton_centre = np.concatenate([p[1] for p in sets]).mean(axis=0)
    scale = np.concatenate([np.full(3, 0.1), np.full(3, 0.05), np.full(len(FIT_EDGES), 0.01)])
    lower = np.concatenate([np.full(6, -np.inf), np.full(len(FIT_EDGES), 0.005)])
    upper = np.concatenate([np.full(6, np.inf), np.full(len(FIT_EDGES), 0.05)])
    r0 = arm.link_radii[list(FIT_EDGES)]

    def solve(x0, nfev):
        return least_squares(residuals, x0, loss="soft_l1", f_scale=f_scale, x_scale=scale,
                             bounds=(lower, upper), max_nfev=nfev)

    starts = []
    for heading in np.linspace(0, 2 * np.pi, headings, endpoint=False):
        x_axis = np.cos(heading) * ref + np.sin(heading) * np.cross(z_axis, ref)
        R = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis]).T  # camera -> robot
        t = -R @ base
        t[:2] -= skeleton_centre[:2]  # the skeleton's centre over the points' centre
        x0 = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t, r0])
        starts.append(solve(x0, 40))
    best = min((solve(s.x, 300) for s in sorted(starts, key=lambda s: s.cost)[:2]),
               key=lambda s: s.cost)
    arm_r, cover_r, _, fitted = parts(best.x)
    arm_r = arm_r[fitted]
    inliers = np.abs(arm_r) < 3 * f_scale
    T = _transform(best.x)
    # the end effector (wrist -> corner -> tool, as built) is on the arm: a wrong pose puts it
    # where there is no arm. Its tip is often unseen (a cup seen from the side), so each view's
    # gap is the median over the whole path, and the views' ``effector_views`` quantile counts
    path = np.linspace(0, 1, 6)[:, None]
    view_gaps = []
    for _, nodes, tree, *_ in sets:
        wrist, tool = nodes[3], nodes[4]
        corner = np.array([tool[0], tool[1], wrist[2]])
        samples = np.concatenate([wrist + path * (corner - wrist), corner + path * (tool - corner)])
        view_gaps.append(float(np.median(tree.query((samples - T[:3, 3]) @ T[:3, :3])[0])))
    tool_gap = float(np.quantile(view_gaps, effector_views))
    return SkeletonFit(T, best.x[6:],
                       residual=float(np.sqrt(np.mean(arm_r[inliers] ** 2))) if inliers.any()
                       else float("inf"),
                       coverage=float(np.mean(np.minimum(np.abs(cover_r), 0.05))),
                       inlier_fraction=float(inliers.mean()) if len(arm_r) else 0.0,
                       tool_gap=tool_gap)


def geometric_candidates(points, normal, offset, *, min_height=0.012, voxel=0.006, eps=0.02,
                         min_points=200):
    """Clusters of points clearly above the table (the arm among them), biggest first.

    Clustering runs on a ``voxel``-sized grid (DBSCAN's memory grows with point density), and
    each point then joins the cluster of its nearest grid point.
    """
    from scipy.spatial import cKDTree

    height = points @ normal + offset
    above = points[(height > min_height) & (height < 0.8)]
    if len(above) < min_points:
        return []
    coarse = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(above)).voxel_down_sample(voxel)
    grid = np.asarray(coarse.points)
    labels = np.asarray(coarse.cluster_dbscan(eps=eps, min_points=4))
    labels = labels[cKDTree(grid).query(above)[1]]
    clusters = []
    for label in np.unique(labels[labels >= 0]):
        member = above[labels == label]
        extent = np.ptp(member, axis=0).max()
        if len(member) >= min_points and 0.08 < extent < 1.0:
            clusters.append(member)
    return sorted(clusters, key=len, reverse=True)


def pose_difference_masks(views, relative_gap=0.01, gap=0.005):
    """The arm in each of several still views: what stands in front of the farthest view.

    Between poses the arm moves and the rest of the scene stays, so at each pixel the farthest
    of the views' depths is background (where some pose left it free), and a view's pixel clearly
    in front of it is arm.
    """
    stack = np.stack([v.depth for v in views]).astype(np.float32)
    far = stack.max(axis=0)
    margin = relative_gap * far + gap * views[0].depth_scale
    return [(d > 0) & (d < far - margin) for d in stack]


def calibrate(views, arm, *, camera="camera", max_residual=None, min_inliers=0.5, max_candidates=5,
              effector_views=1.0):
    """Calibrate one camera from still views of the arm.

    Parameters
    ----------
    views : list of View
    arm : o3dtrack.arm.model.ArmModel
    max_residual : float, metres, optional
        Largest acceptable RMS residual of the fit and mean distance of the links from the
        points. By default the arm's own scale: the links' fitted radii (points farther from a
        link than its own thickness are not on it). The fit is only the start of a refinement
        (``o3dtrack.vision.refine``), so it refuses only what cannot be the arm: the arm not in view,
        or not in the pose given.
    min_inliers : float
        Least share of the fitted points that must lie on the links.
    effector_views : float
        Share of the views in which the end effector must lie on the arm (:func:`fit_skeleton`).

    Returns
    -------
    Calibration (without intrinsic and background; the caller adds them)

    Raises
    ------
    CalibrationError
    """
    full = [points_from_depth(v.depth, v.K, v.depth_scale, 3.0) for v in views]
    sample = np.concatenate(full)[::3]
    normal, offset, inliers = table_plane(sample)
    table_points = sample[inliers]
    if all(v.mask is not None for v in views):
        method = "background"
        masks = [v.mask for v in views]
    elif len(views) > 1 and len({v.depth.shape for v in views}) == 1:
        method = "pose difference"
        masks = pose_difference_masks(views)
    else:
        masks = None
    if masks is not None:
        arm_sets = []
        for v, m in zip(views, masks):
            points = points_from_depth(v.depth, v.K, v.depth_scale, 3.0,
                                       drop_flying_pixels(v.depth, m))
            arm_sets.append(geometric_candidates(points, normal, offset)[:1] if method != "background"
                            else [points])
    else:
        method = "geometry"
        arm_sets = [geometric_candidates(p, normal, offset)[:max_candidates] for p in full]
    if any(len(c) == 0 for c in arm_sets):
        raise CalibrationError("no arm found in the reference recording (nothing stands on the table "
                               "in view)")
    best = None
    # with several views, candidates are paired by rank; one view tries each candidate
    for k in range(max(len(c) for c in arm_sets)):
        clouds = [(c[min(k, len(c) - 1)], v.angles) for c, v in zip(arm_sets, views)]
        fit = fit_skeleton(arm, clouds, (normal, offset, table_points),
                           effector_views=effector_views)
        if best is None or fit.score < best.score:
            best = fit
    poses = [np.degrees(v.angles).round(3).tolist() for v in views if v.held]
    moving = sum(not v.held for v in views)
    shown = ", ".join(map(str, poses)) + (f" (and {moving} training frames)" if moving else "")
    limit = float(np.mean(best.radii)) if max_residual is None else max_residual
    if best.residual > limit or best.coverage > limit or best.inlier_fraction < min_inliers \
            or best.tool_gap > 2 * limit:
        raise CalibrationError(
            f"the skeleton does not fit the cloud: residual {best.residual * 1000:.1f} mm, links "
            f"{best.coverage * 1000:.1f} mm from the points, {best.inlier_fraction:.0%} of the "
            f"points on the links, end effector {best.tool_gap * 1000:.0f} mm from the nearest "
            f"point (limits {limit * 1000:.1f} mm, the links' fitted thickness, twice that for "
            f"the effector, and {min_inliers:.0%}); is the arm in view and held in pose "
            f"{shown}?")
    depth = np.concatenate([c[0][:, 2] for c in arm_sets])
    focal = float(views[0].K[0, 0])
    return Calibration(camera=camera, cam2robot=best.cam2robot, reference_pose_deg=poses,
                       residual_mm=round(best.residual * 1000, 3), intrinsic={},
                       details={"method": method, "frames": [v.frames for v in views if v.held],
                                "training_views": moving,
                                "arm_points": int(sum(len(c[0]) for c in arm_sets)),
                                "inlier_fraction": round(best.inlier_fraction, 4),
                                "coverage_mm": round(best.coverage * 1000, 3),
                                "tool_gap_mm": round(best.tool_gap * 1000, 3),
                                "arm_depth_m": round(float(np.median(depth)), 4),
                                "depth_noise_mm": round(depth_noise(np.median(depth), focal) * 1000, 3),
                                "table_plane": [*np.round(normal, 9).tolist(), round(offset, 9)],
                                "fitted_link_radii_mm": (best.radii * 1000).round(2).tolist()})


def moving_views(recording, arm, background, count=12):
    """Single frames of a training run as views: ``count`` frames spread over the stretch the
    robot log covers, each with the log's pose and the background subtractor's mask."""
    angles, inside = recording.state_at()
    known = np.flatnonzero(inside & np.isfinite(angles).all(axis=1))
    if len(known) == 0:
        raise CalibrationError(f"{recording.path}: no frame within its robot_state.csv")
    views = []
    for i in known[evenly_spaced(len(known), count)]:
        frame = recording.frame(int(i), mask=False, color=False)
        views.append(View(frame.depth, background.predict(frame),
                          arm.check_angles(np.radians(angles[i])), recording.K,
                          recording.depth_scale, 1, held=False))
    return views


def calibrate_recordings(recordings, arm, *, poses_deg=None, background=None, frames=30,
                         max_residual=None, camera=None, training=None):
    """Calibrate one camera from recordings of the arm held still in known poses.

    Parameters
    ----------
    recordings : list of o3dtrack.io.recording.Recording
    poses_deg : list of (3,) or None
        The pose held in each recording; by default every still stretch of each recording's
        robot_state.csv is a pose.
    background : fitted background subtractor, optional
        Segments the arm, with any depth where it never ranged a background
        (``ArmMask.uncalibrated``); without it, the poses' differences (or geometry, for one
        pose) do.
    frames : int
        Frames averaged per pose.
    training : o3dtrack.io.recording.Recording, optional
        A training run of the same camera with its robot log: frames spread over it join the
        holds as further poses (:func:`moving_views`). Three holds pin a skeleton that is not
        the arm's true shape poorly, and one of them may hide part of the arm; the run's poses
        span the working space. Needs ``background``.

    Returns
    -------
    Calibration
    """
    if poses_deg is not None and len(poses_deg) != len(recordings):
        raise CalibrationError(f"give one pose per recording ({len(recordings)}), or none")
    if background is not None:
        background = ArmMask.uncalibrated(background)
    views = []
    for k, rec in enumerate(recordings):
        if poses_deg is not None:
            held = [(None, np.asarray(poses_deg[k], dtype=float))]
        elif rec.robot_state is not None or rec.robot_log_error is not None:
            held = still_segments(rec)
            if not held:
                raise CalibrationError(f"{rec.path}: robot_state.csv never shows the arm still")
        else:
            raise CalibrationError(f"{rec.path}: no robot_state.csv; give the pose held with --pose")
        for indices, pose in held:
            views.append(still_view(rec, arm.check_angles(np.radians(pose)), frames=frames,
                                    background=background, indices=indices))
    camera = camera or recordings[0].path.resolve().name
    share = 1.0
    if training is not None:
        if background is None:
            raise CalibrationError("calibrating with a training run needs the background "
                                   "subtractor (give --background)")
        views += moving_views(training, arm, background)
        share = 0.5
    calib = calibrate(views, arm, camera=camera, max_residual=max_residual, effector_views=share)
    if training is not None:
        calib.details["training_frames"] = str(training.path)
    calib.intrinsic = dict(recordings[0].intrinsic)
    return calib


def pose_error(estimate, truth, reach=0.35):
    """How far an estimated cam2robot is from the true one.

    Returns
    -------
    rotation : float, degrees
    origin : float, metres
        Displacement of the robot origin (the base axis on the table).
    workspace : float, metres
        Largest displacement of a point within ``reach`` of the origin (the arm's working space).
    """
    E = estimate @ np.linalg.inv(truth)  # true robot coordinates -> estimated robot coordinates
    angle = float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
    corners = reach * np.array(np.meshgrid([-1, 1], [-1, 1], [0, 1])).reshape(3, -1).T
    moved = corners @ E[:3, :3].T + E[:3, 3] - corners
    return angle, float(np.linalg.norm(E[:3, 3])), float(np.linalg.norm(moved, axis=1).max())


def workspace_error(estimate, truth, arm, samples=2000):
    """Mean displacement (metres) of the tool positions over the arm's joint space (seeded
    samples within the limits) between two cam2robot estimates: the error a calibration
    puts on every tracked tool position."""
    rng = np.random.default_rng(0)
    angles = rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (samples, 3))
    angles = angles[arm.within_limits(angles)]
    points = np.concatenate([arm.key_points(angles)[:, 1:].reshape(-1, 3)])
    E = estimate @ np.linalg.inv(truth)
    return float(np.linalg.norm(points @ E[:3, :3].T + E[:3, 3] - points, axis=1).mean())


def calibrate_camera(recordings, arm, output, *, background=None, poses_deg=None, frames=30,
                     max_residual=None, training=None, log=None, camera=None):
    """Calibrate one camera and write its calibration file, with its background subtractor
    beside it (the paper's order: record, fit the background, calibrate).

    Parameters
    ----------
    recordings : list of o3dtrack.io.recording.Recording
        Recordings of the arm held still in known poses.
    arm : o3dtrack.arm.model.ArmModel
    output : str or Path
        The calibration file to write.
    background : str or Path, optional
        A training recording to fit the background subtractor on, or a fitted one (.npz).
        Without it the arm is segmented by geometry.
    poses_deg : list of (3,), optional
        The pose held in each recording (default: the still stretches of its robot log).
    frames : int
        Frames averaged per pose.
    max_residual : float, metres, optional
        Largest acceptable fit residual (default: the links' fitted thickness).
    training : str or Path, optional
        The camera's training run: some of its frames join the holds as poses
        (``calibrate_recordings``).
    log : callable(str) or None
    camera : str, optional
        The camera's name [default: the first recording folder's].

    Returns
    -------
    o3dtrack.vision.calibration.Calibration
    """
    from pathlib import Path

    model = None
    if background is not None:
        if Path(background).suffix == ".npz":
            model = KMeansBackground.load(background)
        else:
            if log is not None:
                log(f"fitting the background subtractor on {background} ...")
            model = KMeansBackground().fit(Recording(background))
    calib = calibrate_recordings(recordings, arm, poses_deg=poses_deg, background=model,
                                 frames=frames, max_residual=max_residual, camera=camera,
                                 training=None if training is None else Recording(training))
    calib.save(output, background=model)
    return calib
