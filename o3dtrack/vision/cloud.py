"""Depth to point cloud, flying-pixel removal, the move into the robot frame, and several
cameras' arm clouds fused into one.

:func:`fuse_clouds` merges the clouds on a voxel grid at the coarsest camera's pixel spacing, so
that what two cameras both see counts once and the cost stays flat. In each voxel the points are
averaged with weights of one over each camera's depth variance there (a D435's noise grows as
Z^2), so the nearer camera counts more.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from o3dtrack.errors import O3dTrackError

#: An arm cloud with fewer points than this is a frame without the arm ('no_arm'): at a metre a
#: D435 pixel spans about 2.6 mm, so 80 points cover some 5 cm2, less than one side of one link,
#: too little to tell three angles. Training keeps only the frames the trackers would accept.
MIN_ARM_POINTS = 80
_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def check_transform(T):
    """Return ``T`` as a float (4, 4) rigid transform, or raise ValueError saying what is wrong."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"Expected (4, 4) transform, got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("Expected finite numbers in the transform, got NaN or infinity")
    R = T[:3, :3]
    # checked on every frame's cloud, so without np.allclose (tens of microseconds of argument
    # handling each time); the tolerances are its defaults, and atol=1e-6 for R^T R
    orthogonal = (np.abs(R.T @ R - _EYE3) <= 1e-6 + 1e-5 * _EYE3).all()
    if not orthogonal or np.linalg.det(R) < 0:
        raise ValueError("Expected a rotation (orthogonal, det +1) in the transform")
    if not (np.abs(T[3] - _LAST_ROW) <= 1e-8 + 1e-5 * _LAST_ROW).all():
        raise ValueError(f"Expected last row (0, 0, 0, 1), got {T[3]}")
    return T


def drop_flying_pixels(depth, mask, relative_jump=0.02):
    """Remove masked pixels that lie well behind a masked neighbour (flying pixels at edges).

    A flying pixel mixes a near and a far surface, so it sits behind the nearest valid pixel of its
    3x3 neighbourhood by more than ``relative_jump`` of its depth. Only masked pixels count as
    neighbours, so the arm's silhouette against the background is kept.

    Parameters
    ----------
    depth : ndarray, shape (h, w), uint16
    mask : ndarray, shape (h, w), bool

    Returns
    -------
    ndarray, shape (h, w), bool
    """
    keep = mask & (depth > 0)
    z = np.where(keep, depth, np.uint16(65535)).astype(np.uint16)
    nearest = cv2.erode(z, np.ones((3, 3), np.uint8))
    return keep & (depth.astype(np.float32) - nearest <= relative_jump * depth.astype(np.float32))


def points_from_depth(depth, K, depth_scale=1000.0, depth_max=3.0, mask=None):
    """Back-project depth pixels to camera-frame points.

    Parameters
    ----------
    depth : ndarray, shape (h, w), uint16, ``depth_scale`` units per metre
    K : ndarray, shape (3, 3), pixels
        The intrinsic matrix.
    depth_max : float, metres
        Pixels at or beyond this are dropped (as Open3D does).
    mask : ndarray, shape (h, w), bool, optional
        Pixels to use (all valid pixels by default).

    Returns
    -------
    ndarray, shape (n, 3), float64, metres, camera frame (x right, y down, z ahead)
    """
    if depth.ndim != 2:
        raise ValueError(f"Expected a (h, w) depth image, got shape {depth.shape}")
    use = depth > 0 if mask is None else mask & (depth > 0)
    v, u = np.nonzero(use)
    z = depth[v, u] / float(depth_scale)
    keep = z < depth_max  # as Open3D truncates
    v, u, z = v[keep], u[keep], z[keep]
    K = np.asarray(K, dtype=float)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def robot_from_camera(points, cam2robot):
    """Points (n, 3) in the camera frame moved into the robot frame by ``cam2robot`` (4, 4)."""
    T = check_transform(cam2robot)
    return np.asarray(points) @ T[:3, :3].T + T[:3, 3]


def to_open3d(points):
    """An ``open3d.t.geometry.PointCloud`` of (n, 3) points."""
    return o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))


def arm_cloud(frame, mask, cam2robot=None, depth_max=3.0, flying=True):
    """The arm's points of a frame: masked depth, flying pixels removed, optionally in the robot frame.

    Parameters
    ----------
    frame : o3dtrack.io.recording.Frame
    mask : ndarray, shape (h, w), bool
    cam2robot : ndarray, shape (4, 4), optional

    Returns
    -------
    ndarray, shape (n, 3), metres
    """
    # work inside the mask's bounding box (plus the neighbours the flying-pixel test reads)
    u, v, w, h = cv2.boundingRect(mask.view(np.uint8))
    if w == 0 or h == 0:
        return np.empty((0, 3))
    v0, u0 = max(v - 1, 0), max(u - 1, 0)
    rows, cols = slice(v0, v + h + 1), slice(u0, u + w + 1)
    depth, mask = frame.depth[rows, cols], mask[rows, cols]
    if flying:
        mask = drop_flying_pixels(depth, mask)
    K = np.array(frame.K, dtype=float)
    K[0, 2] -= u0
    K[1, 2] -= v0
    points = points_from_depth(depth, K, frame.depth_scale, depth_max, mask)
    return points if cam2robot is None else robot_from_camera(points, cam2robot)


def mean_distance(points_a, points_b):
    """Mean distance from each point of ``points_a`` (n, 3) to its nearest neighbour in ``points_b``."""
    from scipy.spatial import cKDTree

    if len(points_a) == 0 or len(points_b) == 0:
        return float("nan")
    return float(cKDTree(points_b).query(points_a)[0].mean())


def write_cloud(path, points):
    """Write points (n, 3) to a .ply or .pcd file (Open3D picks the format from the suffix)."""

    if not o3d.t.io.write_point_cloud(str(path), to_open3d(points)):
        raise O3dTrackError(f"{path}: cannot write the point cloud (a .ply or .pcd path in an "
                            "existing folder?)")
    return path


def fuse_clouds(clouds, cameras, focal):
    """One cloud (m, 3), robot frame, of several cameras' arm clouds (see the module).

    Parameters
    ----------
    clouds : list of ndarray (n_i, 3), robot frame
    cameras : list of ndarray (4, 4)
        Each cloud's cam2robot.
    focal : list of float, pixels
        Each camera's focal length.
    """
    clouds = [np.asarray(c, float) for c in clouds]
    if len(clouds) == 1:
        return clouds[0]
    depth = [(c - T[:3, 3]) @ T[:3, :3][:, 2] for c, T in zip(clouds, cameras)]
    spacing = max(float(np.median(z)) / f for z, f in zip(depth, focal) if len(z))
    weights = np.concatenate([1.0 / np.maximum(z, 0.1) ** 4 / depth_noise(1.0, f) ** 2
                              for z, f in zip(depth, focal)])
    points = np.concatenate(clouds)
    cells = np.floor(points / spacing).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, cell = np.unique(key, return_inverse=True)
    total = np.bincount(cell, weights)
    return np.stack([np.bincount(cell, weights * points[:, j]) / total for j in range(3)], axis=1)


def depth_noise(z, focal, baseline=0.05, subpixel=0.08):
    """RMS depth noise (metres) of a D435-like stereo camera at depth ``z``: Z^2 s / (f B)."""
    return float(z) ** 2 * subpixel / (focal * baseline)
