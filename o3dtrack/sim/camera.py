"""A simulated Intel RealSense D435: pinhole rays cast with Open3D, and the D435 depth noise model.

The noise model follows Intel's documentation of the D435: disparity noise of ``subpixel`` pixels, so
the depth RMS grows as Z^2 * s / (f * B); stereo occlusion (the shadow beside near objects and the
invalid band on the left edge, about B * f / Z pixels wide), holes and flying pixels at depth edges,
dropouts on grazing surfaces and at random, a minimum range of f * B / 126, and 1 mm quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.special import ndtri

D435_WIDTH, D435_HEIGHT, D435_FX = 640, 480, 384.0
#: The D435's depth modes simulated, (width, height) -> focal length in pixels: 640x480 is the
#: sensor binned to a 4:3 window, the others its 1280x720 full field (fx 640) scaled.
D435_MODES = {(640, 480): D435_FX, (848, 480): 424.0, (1280, 720): 640.0}
D435_BASELINE = 0.050       # metres
D435_SUBPIXEL = 0.08        # pixels RMS
D435_MAX_DISPARITY = 126.0  # pixels: sets the minimum range
D435_MAX_RANGE = 10.0       # metres


def d435_K(width=D435_WIDTH, height=D435_HEIGHT, fx=D435_FX):
    """A D435 depth intrinsic matrix, shape (3, 3), principal point at the image centre."""
    return np.array([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])


def look_at(position, target, up=(0.0, 0.0, 1.0)):
    """cam2robot (4, 4) of a camera at ``position`` looking at ``target`` (x right, y down, z ahead)."""
    position, target = np.asarray(position, float), np.asarray(target, float)
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = position
    return T


@dataclass
class NoiseModel:
    """D435 depth noise. ``NoiseModel.none()`` keeps only the 1 mm quantisation.

    Attributes
    ----------
    subpixel : float, pixels RMS of disparity
    correlated : float in [0, 1]
        Share of the disparity noise variance that is spatially smooth (the matching window).
    stereo_occlusion : bool
        Invalidate what the second imager cannot see: the left band and shadows beside objects.
    edge_hole, edge_flying : float
        Probabilities that a pixel at a depth edge is a hole, or a flying pixel between the surfaces.
    grazing_cos : float
        Below this cosine of incidence, pixels drop out with a probability that rises to 1.
    dropout : float
        Probability of a random invalid pixel.
    """

    subpixel: float = D435_SUBPIXEL
    correlated: float = 0.5
    stereo_occlusion: bool = True
    edge_hole: float = 0.3
    edge_flying: float = 0.25
    grazing_cos: float = 0.2
    dropout: float = 0.003
    enabled: bool = True

    @classmethod
    def none(cls):
        return cls(subpixel=0.0, correlated=0.0, stereo_occlusion=False, edge_hole=0.0,
                   edge_flying=0.0, grazing_cos=0.0, dropout=0.0, enabled=False)

    @classmethod
    def from_name(cls, name):
        if name == "d435":
            return cls()
        if name == "none":
            return cls.none()
        raise ValueError(f"unknown noise model {name!r}; expected 'd435' or 'none'")


class DepthCamera:
    """A pinhole depth + colour camera in the robot frame.

    Parameters
    ----------
    name : str
    cam2robot : ndarray, shape (4, 4), metres
    K : ndarray, shape (3, 3), pixels
        The intrinsic matrix.
    width, height : int
    baseline : float, metres
        Stereo baseline; the second imager sits at +x in the camera frame.
    """

    def __init__(self, name, cam2robot, K=None, width=D435_WIDTH, height=D435_HEIGHT,
                 baseline=D435_BASELINE):
        self.name = name
        self.cam2robot = np.asarray(cam2robot, dtype=float)
        if self.cam2robot.shape != (4, 4):
            raise ValueError(f"Expected (4, 4) transform, got {self.cam2robot.shape}")
        self.K = d435_K(width, height) if K is None else np.asarray(K)
        self.width, self.height, self.baseline = int(width), int(height), float(baseline)
        K = self.K
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        # Camera-frame directions with unit z, through pixel indices as Open3D back-projects them:
        # a ray's hit distance t is then the pixel's depth Z.
        self.directions_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1],
                                        np.ones_like(u, dtype=float)], axis=-1)
        R, c = self.cam2robot[:3, :3], self.cam2robot[:3, 3]
        d = self.directions_cam @ R.T
        self.rays = np.concatenate([np.broadcast_to(c, d.shape), d], axis=-1).astype(np.float32)
        self.view_cos = 1.0 / np.linalg.norm(self.directions_cam, axis=-1)

    @property
    def focal(self):
        return float(self.K[0, 0])

    def project(self, points):
        """Pixel coordinates (n, 2) and depth (n,) of robot-frame points (n, 3), metres."""
        robot2cam = np.linalg.inv(self.cam2robot)
        p = points @ robot2cam[:3, :3].T + robot2cam[:3, 3]
        z = p[:, 2]
        uv = (p[:, :2] / z[:, None]) * np.diag(self.K)[:2] + self.K[:2, 2]
        return uv, z

    def cast(self, scene, rows=slice(None), cols=slice(None)):
        """Cast the rays of an image window against an Open3D RaycastingScene.

        Returns
        -------
        depth : ndarray, shape (h, w), metres, inf where nothing is hit
        normals : ndarray, shape (h, w, 3), robot frame
        ids : ndarray, shape (h, w), uint32, triangle index (invalid id where nothing is hit)
        """
        rays = np.ascontiguousarray(self.rays[rows, cols])
        shape = rays.shape[:2]
        hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)), nthreads=1)
        depth = hit["t_hit"].numpy().reshape(shape)
        normals = hit["primitive_normals"].numpy().reshape(shape + (3,))
        ids = hit["primitive_ids"].numpy().reshape(shape)
        return depth, normals, ids

    def incidence_cos(self, normals, rows=slice(None), cols=slice(None)):
        """|cos| of the angle between each ray of a window and its surface normal (robot frame)."""
        d = self.rays[rows, cols, 3:]
        if normals.shape != d.shape:
            raise ValueError(f"Expected normals of shape {d.shape}, got {normals.shape}")
        return np.abs(np.sum(d * normals, axis=-1)) * self.view_cos[rows, cols]

    # ------------------------------------------------------------------ noise
    def noisy_depth(self, depth, incidence_cos, noise, rng):
        """Apply the D435 noise model to a clean depth image.

        Parameters
        ----------
        depth : ndarray, shape (h, w), metres, inf or 0 where nothing is hit
        incidence_cos : ndarray, shape (h, w)
        noise : NoiseModel
        rng : numpy.random.Generator

        Returns
        -------
        ndarray, shape (h, w), metres, 0 where the camera reports no depth
        """
        f, b = self.focal, self.baseline
        z = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0)).astype(np.float32, copy=False)
        if not noise.enabled:
            return z
        valid = (z >= f * b / D435_MAX_DISPARITY) & (z <= D435_MAX_RANGE)
        disparity = np.zeros_like(z)
        np.divide(np.float32(f * b), z, out=disparity, where=valid)
        if noise.stereo_occlusion:
            valid &= ~_stereo_occluded(disparity, valid)
        edges = _depth_edges(z, valid)
        if noise.subpixel > 0:
            disparity += np.float32(noise.subpixel) * _disparity_noise(z.shape, noise.correlated, rng)
        valid &= disparity > 0
        out = np.zeros_like(z)
        np.divide(np.float32(f * b), disparity, out=out, where=valid)
        draw = rng.random(z.shape, dtype=np.float32)
        if noise.edge_flying > 0:
            flying = edges & (draw < noise.edge_flying) & valid
            kernel = np.ones((3, 3), np.uint8)
            far = cv2.dilate(out, kernel)
            near = cv2.erode(np.where(out > 0, out, np.float32(np.inf)), kernel)
            mix = rng.random(int(flying.sum()), dtype=np.float32)
            out[flying] = near[flying] + (far[flying] - near[flying]) * mix
        holes = edges & (draw >= noise.edge_flying) & (draw < noise.edge_flying + noise.edge_hole)
        if noise.grazing_cos > 0:
            grazing = np.flatnonzero(incidence_cos < noise.grazing_cos)
            keep = rng.random(grazing.size, dtype=np.float32) \
                <= incidence_cos.ravel()[grazing] / noise.grazing_cos
            holes.ravel()[grazing[~keep]] = True
        if noise.dropout > 0:
            holes |= draw > 1 - noise.dropout
        out[holes | ~valid] = 0.0
        return out


def depth_image(z, depth_scale=1000.0):
    """Quantise depth in metres to uint16 ``depth_scale`` units (0 stays invalid)."""
    return np.clip(np.rint(z * depth_scale), 0, 65535).astype(np.uint16)


def _stereo_occluded(disparity, valid):
    """Pixels the second imager (at +x) cannot see: out of its view, or hidden by a nearer surface.

    A point at column u appears in the second image at u - d. Along a row, it is hidden when some
    pixel to its right lands at or left of that column (the ordering constraint).
    """
    h, w = disparity.shape
    u_right = np.where(valid, np.arange(w, dtype=np.float32) - disparity, np.float32(np.inf))
    suffix_min = np.minimum.accumulate(u_right[:, ::-1], axis=1)[:, ::-1]
    nearest_right = np.concatenate([suffix_min[:, 1:], np.full((h, 1), np.inf, np.float32)], axis=1)
    return valid & ((u_right < 0) | (u_right >= nearest_right))


def _depth_edges(z, valid, relative_jump=0.03):
    """Pixels beside a depth discontinuity (a jump of more than ``relative_jump`` of the depth)."""
    zf = np.where(valid, z, np.float32(0))
    kernel = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(zf, kernel)
    zmin = cv2.erode(np.where(valid, zf, np.float32(np.inf)), kernel)
    return valid & ((zmax - zmin) > relative_jump * zf)


_SMOOTH_SIGMA = 1.5
# Gaussian quantiles at 256 levels, scaled to unit variance: drawing bytes through this table
# (cv2.LUT) is ten times faster than numpy's standard_normal; the tails stop at 2.9 sigma.
_GAUSS_TABLE = ndtri((np.arange(256) + 0.5) / 256)
_GAUSS_TABLE = (_GAUSS_TABLE / _GAUSS_TABLE.std()).astype(np.float32)


def standard_normal(rng, shape, scale=1.0):
    """Near-Gaussian float32 samples of std ``scale``, drawn from ``rng`` through a quantile table."""
    n = int(np.prod(shape))
    draws = np.frombuffer(rng.bytes(n), dtype=np.uint8).reshape(-1, 1)
    table = _GAUSS_TABLE if scale == 1.0 else _GAUSS_TABLE * np.float32(scale)
    return cv2.LUT(draws, table).reshape(shape)


def _disparity_noise(shape, correlated, rng):
    """Unit-variance disparity noise: a white part and a spatially smooth part."""
    white = standard_normal(rng, shape)
    if correlated <= 0:
        return white
    k = cv2.getGaussianKernel(9, _SMOOTH_SIGMA)
    smooth = cv2.sepFilter2D(standard_normal(rng, shape), -1, k, k, borderType=cv2.BORDER_REFLECT)
    # std of white noise through the separable kernel is sum(k^2)
    return np.float32(np.sqrt(1 - correlated)) * white + \
        np.float32(np.sqrt(correlated) / np.sum(k ** 2)) * smooth
