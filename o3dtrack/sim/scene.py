"""The simulated scene: the arm's surface posed from its kinematics, a table, a wall and clutter.

Geometry is kept as plain triangle arrays so that a posed arm is a few matrix products; the
camera (``o3dtrack.sim.camera``) casts rays against it with Open3D's RaycastingScene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from o3dtrack.arm.model import LINKS
from o3dtrack.errors import ConfigError

#: Mask labels, as a recording's ``masks/`` images hold them: moving arm parts, the static base,
#: anything else.
MOVING, STATIC_BASE, BACKGROUND = 255, 128, 0
#: Textures drawn over a triangle's albedo.
PLAIN, WOOD, PLASTER = 0, 1, 2


@dataclass
class Mesh:
    """Triangles with a per-triangle albedo and texture.

    Attributes
    ----------
    vertices : ndarray, shape (n, 3), metres
    triangles : ndarray, shape (m, 3), int
    albedo : ndarray, shape (m, 3), RGB in [0, 1]
    material : ndarray, shape (m,), int: PLAIN, WOOD or PLASTER
    """

    vertices: np.ndarray
    triangles: np.ndarray
    albedo: np.ndarray
    material: np.ndarray

    @staticmethod
    def concatenate(meshes):
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(np.concatenate([m.vertices for m in meshes]),
                    np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]),
                    np.concatenate([m.albedo for m in meshes]),
                    np.concatenate([m.material for m in meshes]))

    def transformed(self, T):
        """A copy moved by the (4, 4) transform ``T``."""
        return Mesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.triangles, self.albedo,
                    self.material)


def box(size, center=(0.0, 0.0, 0.0), albedo=(0.5, 0.5, 0.5), material=PLAIN):
    """An axis-aligned box, ``size`` (3,) metres, centred at ``center``."""
    legacy = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(legacy.vertices) - np.asarray(size) / 2 + np.asarray(center)
    return _mesh(v, np.asarray(legacy.triangles), albedo, material)


def cylinder(radius, height, center=(0.0, 0.0, 0.0), axis=2, albedo=(0.5, 0.5, 0.5),
             resolution=24):
    """A closed cylinder along coordinate ``axis`` (0, 1 or 2), centred at ``center``."""
    legacy = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=resolution,
                                                       split=1)
    v = np.asarray(legacy.vertices)
    v = np.roll(v, axis - 2, axis=1) if axis != 2 else v
    return _mesh(v + np.asarray(center), np.asarray(legacy.triangles), albedo)


def _mesh(vertices, triangles, albedo, material=PLAIN):
    return Mesh(np.asarray(vertices, dtype=float), np.asarray(triangles, dtype=np.int64),
                np.tile(np.asarray(albedo, dtype=float), (len(triangles), 1)),
                np.full(len(triangles), material))


def frame_transform(origin, x_axis, z_hint):
    """The (4, 4) transform of a frame at ``origin`` with x along ``x_axis`` and z near ``z_hint``."""
    x = np.asarray(x_axis, float) / np.linalg.norm(x_axis)
    y = np.cross(z_hint, x)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
    T[:3, 3] = origin
    return T


ARM_ALBEDO = (0.10, 0.10, 0.11)
JOINT_ALBEDO = (0.55, 0.56, 0.58)


class ArmSurface:
    """The arm's outer surface in parts, each rigid in its link's frame
    (``o3dtrack.arm.model.ArmModel.link_frames``), plus the static base.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
        Its base_radius and base_height give the static base; its ``surface`` dictionary the
        default parts' widths and radii (metres). An arm read from a URDF brings its own
        meshes, base included.
    parts : dict of str to Mesh, optional
        A mesh for each of ``o3dtrack.arm.model.LINKS`` in that link's frame (default: boxes and
        cylinders sized by ``arm.surface``; ``o3dtrack.sim.variants`` makes others).
    """

    def __init__(self, arm, parts=None):

        self.arm = arm
        if arm.meshes is not None:  # a URDF's surfaces
            given = {name: Mesh(np.asarray(v, float), np.asarray(f, np.int64),
                                np.asarray(albedo, float), np.full(len(f), PLAIN))
                     for name, (v, f, albedo) in arm.meshes.items()}
            self.base = given.pop("base")
            parts = given if parts is None else parts
        elif arm.base_radius is None or arm.base_height is None:
            raise ConfigError("arm description has no base_mm: the simulator needs the base's size")
        else:
            self.base = cylinder(arm.base_radius, arm.base_height,
                                 center=(0, 0, arm.base_height / 2), albedo=ARM_ALBEDO,
                                 resolution=32)
        if parts is None:
            try:
                parts = default_parts(arm, arm.surface)
            except KeyError as exc:
                raise ConfigError(f"arm description has no surface_mm entry {exc}") from None
        missing = [name for name in LINKS if name not in parts]
        if missing:
            raise ValueError(f"Expected a mesh for every link, missing {', '.join(missing)}")
        self.parts = [parts[name] for name in LINKS]

    def moving(self, angles):
        """The moving parts (turret, links, end effector) posed at ``angles`` (3,) radians."""
        frames = self.arm.link_frames(angles)
        return Mesh.concatenate([part.transformed(T) for part, T in zip(self.parts, frames)])


def default_parts(arm, s, albedo=ARM_ALBEDO):
    """The plain arm: a box per link and cylinders at the joints, sized by ``s`` (``surface_mm``
    entries in metres), each in its link's frame."""
    fwd, down = arm.effector_forward, arm.effector_down
    return {
        # the shoulder block on top of the static base, carrying the lower arm
        "turret": Mesh.concatenate([
            box((2 * s["turret_radius"], s["turret_width"], 2 * s["lower_arm_thickness"]),
                center=(arm.shoulder_offset, 0, arm.shoulder_height), albedo=albedo),
            cylinder(s["lower_arm_thickness"] * 0.6, s["turret_width"] + 0.01,
                     center=(arm.shoulder_offset, 0, arm.shoulder_height), axis=1,
                     albedo=JOINT_ALBEDO),
        ]),
        "lower": Mesh.concatenate([
            box((arm.lower_arm, s["lower_arm_width"], s["lower_arm_thickness"]),
                center=(arm.lower_arm / 2, 0, 0), albedo=albedo),
            cylinder(s["lower_arm_thickness"] * 0.55, s["lower_arm_width"] + 0.008, axis=1,
                     center=(arm.lower_arm, 0, 0), albedo=JOINT_ALBEDO),
        ]),
        "fore": box((arm.forearm, s["forearm_width"], s["forearm_thickness"]),
                    center=(arm.forearm / 2, 0, 0), albedo=albedo),
        "effector": Mesh.concatenate([
            cylinder(s["wrist_radius"], s["forearm_width"] + 0.01, axis=1, albedo=JOINT_ALBEDO),
            box((fwd + s["effector_radius"], 2 * s["effector_radius"], 2 * s["wrist_radius"]),
                center=((fwd + s["effector_radius"]) / 2, 0, 0), albedo=albedo),
            cylinder(s["effector_radius"], down - 0.01, center=(fwd, 0, -(down - 0.01) / 2),
                     albedo=albedo),
            cylinder(s["effector_radius"] * 0.7, 0.01, center=(fwd, 0, -down + 0.005),
                     albedo=JOINT_ALBEDO),
        ]),
    }


def static_scene(seed=0, clutter=6, cameras=()):
    """Table, floor, back wall and ``clutter`` random objects; the arm's base is separate.

    ``cameras`` (positions, robot frame) keep their view of the arm clear: the wall stands behind
    any camera placed behind the arm, and no object stands between a camera and the arm.

    Returns
    -------
    Mesh
        In the robot frame (origin on the table at the base axis, z up), metres.
    """
    rng = np.random.default_rng(seed)
    cameras = np.asarray(cameras, float).reshape(-1, 3)
    wall = min([-0.56] + [x - 0.4 for x in cameras[:, 0]])
    parts = [
        box((1.8, 1.9, 0.03), center=(0.35, 0.0, -0.015), albedo=(0.62, 0.48, 0.33),
            material=WOOD),  # table
        box((4.0, 4.0, 0.02), center=(0.5, 0.0, -0.76), albedo=(0.33, 0.33, 0.36)),     # floor
        box((0.02, 4.0, 2.4), center=(wall, 0.0, 0.45), albedo=(0.80, 0.80, 0.76),
            material=PLASTER),  # wall
    ]
    placed = 0
    while placed < clutter:
        radius, azimuth = rng.uniform(0.45, 0.75), rng.uniform(np.pi * 0.45, np.pi * 1.55)
        x, y = radius * np.cos(azimuth), radius * np.sin(azimuth)
        if x < -0.5 or any(_distance_to_sight(c[:2], (x, y)) < 0.2 for c in cameras):
            continue
        height = rng.uniform(0.04, 0.3)
        colour = rng.uniform(0.15, 0.9, 3)
        if rng.random() < 0.5:
            size = (rng.uniform(0.05, 0.18), rng.uniform(0.05, 0.18), height)
            part = box(size, albedo=colour)
            T = frame_transform((x, y, height / 2), (np.cos(rng.uniform(0, np.pi)),
                                                     np.sin(rng.uniform(0, np.pi)), 0), (0, 0, 1))
            parts.append(part.transformed(T))
        else:
            parts.append(cylinder(rng.uniform(0.025, 0.07), height, center=(x, y, height / 2),
                                  albedo=colour))
        placed += 1
    return Mesh.concatenate(parts)


def _distance_to_sight(camera_xy, point_xy):
    """Horizontal distance of a point from the line of sight between a camera and the base axis."""
    c, p = np.asarray(camera_xy, float), np.asarray(point_xy, float)
    t = np.clip(p @ c / (c @ c), 0.0, 1.0)
    return float(np.linalg.norm(p - t * c))
