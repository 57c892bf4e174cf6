"""Render a camera's colour, depth and ground-truth mask of the simulated scene at an arm state."""

from __future__ import annotations

import zlib

import numpy as np
import open3d as o3d

from o3dtrack.sim.camera import depth_image, standard_normal
from o3dtrack.sim.scene import BACKGROUND, MOVING, PLASTER, STATIC_BASE, WOOD, Mesh

_LIGHT = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
_AMBIENT, _DIFFUSE, _HEADLIGHT = 0.3, 0.55, 0.2
_SENSOR_NOISE = 1.5  # 8-bit levels RMS


def _raycasting_scene(mesh):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene


class Renderer:
    """Static scene cast once per camera; only the moving arm is cast per frame, in its window.

    Parameters
    ----------
    surface : o3dtrack.sim.scene.ArmSurface
    background : Mesh
        Static scene without the arm's base.
    """

    def __init__(self, surface, background):
        self.surface = surface
        static = Mesh.concatenate([background, surface.base])
        self._albedo = static.albedo.astype(np.float32)
        self._materials = static.material
        self._labels = np.concatenate([np.full(len(background.triangles), BACKGROUND),
                                       np.full(len(surface.base.triangles), STATIC_BASE)])
        self._scene = _raycasting_scene(static)
        self._cache = {}

    def _static(self, camera):
        """Depth, incidence, shaded colour and labels of the static scene seen by ``camera``."""
        if camera.name not in self._cache:
            depth, normals, ids = camera.cast(self._scene)
            hit = np.isfinite(depth)
            idx = np.where(hit, ids, 0).astype(np.int64)
            points = camera.rays[..., :3] + camera.rays[..., 3:] * np.where(hit, depth, 0)[..., None]
            albedo = self._albedo[idx] * _texture(self._materials[idx], points)[..., None]
            cos = camera.incidence_cos(normals)
            colour = np.where(hit[..., None], albedo * _shade(normals, cos)[..., None], 0.0)
            mask = np.where(hit, self._labels[idx], BACKGROUND).astype(np.uint8)
            self._cache[camera.name] = (depth, cos, colour.astype(np.float32), mask)
        return self._cache[camera.name]

    def render(self, camera, angles, *, noise, rng, timestamp=0.0, depth_scale=1000.0,
               flicker=0.03):
        """One frame.

        Parameters
        ----------
        camera : o3dtrack.sim.camera.DepthCamera
        angles : ndarray, shape (3,), radians
        noise : o3dtrack.sim.camera.NoiseModel
        rng : numpy.random.Generator
        timestamp : float, seconds (drives the lighting flicker)

        Returns
        -------
        color : ndarray, (h, w, 3) uint8 RGB
        depth : ndarray, (h, w) uint16 in ``depth_scale`` units
        mask : ndarray, (h, w) uint8: 255 moving arm, 128 static base, 0 elsewhere
        """
        depth0, cos0, colour0, mask0 = self._static(camera)
        depth, cos, colour, mask = depth0.copy(), cos0.copy(), colour0.copy(), mask0.copy()
        arm = self.surface.moving(angles)
        window = _window(camera, arm.vertices)
        if window is not None:
            rows, cols = window
            d, normals, ids = camera.cast(_raycasting_scene(arm), rows, cols)
            front = d < depth[rows, cols]
            if front.any():
                c = camera.incidence_cos(normals, rows, cols)
                shaded = arm.albedo[ids[front].astype(np.int64)] * _shade(normals[front], c[front])[:, None]
                for target, value in ((depth, d), (cos, c)):
                    target[rows, cols][front] = value[front]
                colour[rows, cols][front] = shaded
                mask[rows, cols][front] = MOVING
        z = camera.noisy_depth(depth, cos, noise, rng)
        return _expose(colour, timestamp, camera, rng, flicker), depth_image(z, depth_scale), mask


def _window(camera, vertices, margin=2):
    """Image rows and columns that the points can cover, or None if they are out of view."""
    uv, z = camera.project(vertices)
    if np.any(z <= 0.05):
        return slice(None), slice(None)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - margin
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + margin + 1
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, camera.width), min(v1, camera.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return slice(v0, v1), slice(u0, u1)


def _shade(normals, incidence_cos):
    return _AMBIENT + _DIFFUSE * np.clip(normals @ _LIGHT, 0, None) + _HEADLIGHT * incidence_cos


def _texture(materials, points):
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    wood = 0.92 + 0.08 * np.sin(45 * x + 4 * np.sin(7 * y))
    plaster = 0.95 + 0.05 * np.sin(23 * y) * np.sin(17 * z)
    return np.select([materials == WOOD, materials == PLASTER], [wood, plaster], 1.0)


def _expose(colour, timestamp, camera, rng, flicker):
    """Linear colour to 8-bit with mains-like flicker, a slowly drifting gradient and sensor noise."""
    phase = zlib.crc32(camera.name.encode()) % 997 / 997 * 2 * np.pi
    gain = 1 + flicker * np.sin(2 * np.pi * 0.5 * timestamp + phase) + flicker / 3 * rng.standard_normal()
    ramp = 1 + flicker * np.sin(2 * np.pi * timestamp / 7) * np.linspace(-0.5, 0.5, camera.width)
    h, w, _ = colour.shape
    row = np.repeat((255 * gain * ramp).astype(np.float32), 3)  # one factor per column and channel
    image = colour.reshape(h, 3 * w) * row
    image += standard_normal(rng, image.shape, scale=_SENSOR_NOISE)
    return np.clip(image, 0, 255, out=image).astype(np.uint8).reshape(h, w, 3)
