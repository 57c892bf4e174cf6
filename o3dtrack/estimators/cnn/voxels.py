"""The arm cloud as a sparse voxel grid of fixed extent (1 mm voxels by default)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o3dtrack.arm.kernels import occupied_voxels


@dataclass(frozen=True)
class VoxelGrid:
    """A fixed box in the robot frame cut into cubic voxels.

    Attributes
    ----------
    origin : ndarray, shape (3,), metres
        The box's lowest corner.
    size : ndarray, shape (3,), int
        Voxels along x, y, z.
    voxel : float, metres
    """

    origin: np.ndarray
    size: np.ndarray
    voxel: float

    @classmethod
    def for_arm(cls, arm, voxel=0.001, margin=0.03, width=0.1):
        """The box the arm can reach when it points along +x (B = 90 deg), plus ``margin``.

        x runs from behind the base axis (a lower arm leaning back) to the full reach, y over
        +-``width`` about the arm's plane, z from the table to the highest reach.
        """
        reach = arm.shoulder_offset + arm.lower_arm + arm.forearm + arm.effector_forward + margin
        top = arm.shoulder_height + arm.lower_arm + arm.forearm + margin
        low = np.array([arm.shoulder_offset - arm.lower_arm - margin, -width, -margin])
        high = np.array([reach, width, top])
        size = np.ceil((high - low) / voxel).astype(int)
        return cls(low, size, float(voxel))

    def to_dict(self):
        return {"origin_m": self.origin.tolist(), "size": self.size.tolist(), "voxel_m": self.voxel}

    @classmethod
    def from_dict(cls, data):
        return cls(np.asarray(data["origin_m"], float), np.asarray(data["size"], int),
                   float(data["voxel_m"]))

    def voxels_from_cloud(self, points):
        """Occupied voxels of a cloud: unique integer coordinates (m, 3), points outside dropped.

        Parameters
        ----------
        points : ndarray, shape (n, 3), metres, robot frame

        Returns
        -------
        ndarray, shape (m, 3), int64, each axis in [0, size)
        """

        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"Expected points of shape (n, 3), got {points.shape}")
        return occupied_voxels(points, np.asarray(self.origin, float), 1.0 / self.voxel,
                               np.asarray(self.size, np.int64))

    def centres(self, ijk):
        """Voxel centres (m, 3), metres, of integer coordinates (m, 3)."""
        return self.origin + (np.asarray(ijk) + 0.5) * self.voxel


def heading_of_cloud(points, min_radius):
    """The arm's heading B (radians) seen in its cloud, robot frame.

    The arm's links lie in one vertical plane through the base axis, so the principal direction
    of the points' horizontal positions (those at least ``min_radius`` from the axis, past the
    base) is that plane. Of its two senses, the arm points into x >= 0 (B in 0..pi); within 10 deg
    of the y axis, where that cannot tell, the side holding more of the points' spread decides.

    Returns
    -------
    float
        B = azimuth + pi/2; pi/2 (straight ahead) when the cloud has too few points to tell.
    """
    xy = np.asarray(points, dtype=float)[:, :2]
    far = xy[np.einsum("ij,ij->i", xy, xy) > min_radius ** 2]
    if len(far) < 10:
        return np.pi / 2
    # principal direction of the horizontal positions, about the base axis (not their mean)
    scatter = far.T @ far
    _, vectors = np.linalg.eigh(scatter)
    d = vectors[:, 1]
    if abs(d[0]) < np.sin(np.radians(10)):
        if (far @ d).sum() < 0:
            d = -d
    elif d[0] < 0:
        d = -d
    return float(np.arctan2(d[1], d[0]) + np.pi / 2)


def rotate_about_z(points, angle):
    """Points (n, 3) turned by ``angle`` (radians) about the robot's z (base) axis."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(points) @ R.T
