"""Arms and rigs the trackers were not built on, to test that they generalise.

The trackers assume only the kinematics; these variants change everything else:

- ``detailed``: a uArm Swift Pro as it is built. The forearm bar runs 12 mm above the elbow-wrist
  pin line at the elbow and 5 mm at the wrist, the lower arm carries the rods of its two
  parallelograms beside and behind it, stepper motors stand out at both sides of the turret, and
  the end effector is a motor block at the wrist with the suction cup hanging below it. Matte black.
- ``random``: seeded; each link's body offset 0-15 mm from its pin line, its width and thickness
  scaled 0.6-1.6 times, and extras (a gripper instead of the cup, a cable along the arm, motor
  blocks at the joints) drawn at random.

A rig is the cameras: ``random_rig`` places each at 0.7-1.4 m, any azimuth around the arm (at
least 40 degrees apart), 0.2-0.8 m high, looking near the arm with some tilt and roll.
"""

from __future__ import annotations

import numpy as np

from o3dtrack.errors import ConfigError
from o3dtrack.sim.camera import DepthCamera, look_at
from o3dtrack.sim.scene import (
    ARM_ALBEDO,
    JOINT_ALBEDO,
    Mesh,
    box,
    cylinder,
    default_parts,
    frame_transform,
)

ARM_VARIANTS = ("default", "detailed", "random")
RIGS = ("default", "random")
MATTE_BLACK = (0.05, 0.05, 0.055)
MM = 0.001


def oriented_box(start, end, width, thickness, albedo=ARM_ALBEDO, up=(0.0, 0.0, 1.0)):
    """A box from ``start`` to ``end`` (link frame), ``width`` along y and ``thickness`` across."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    length = np.linalg.norm(end - start)
    T = frame_transform((start + end) / 2, end - start, up)
    return box((length, width, thickness), albedo=albedo).transformed(T)


def rod(start, end, radius, albedo=ARM_ALBEDO):
    """A cylinder from ``start`` to ``end`` (link frame)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    length = np.linalg.norm(end - start)
    axis = (end - start) / length
    hint = (1.0, 0.0, 0.0) if abs(axis[0]) < 0.9 else (0.0, 1.0, 0.0)
    T = frame_transform((start + end) / 2, np.cross(hint, axis), axis)  # z along the rod
    return cylinder(radius, length, albedo=albedo, resolution=12).transformed(T)


def detailed_parts(arm):
    """The uArm Swift Pro as described in the module docstring (link frames, metres)."""
    L, F = arm.lower_arm, arm.forearm
    fwd, down = arm.effector_forward, arm.effector_down
    c = MATTE_BLACK
    x0, z0 = arm.shoulder_offset, arm.shoulder_height
    turret = Mesh.concatenate([
        box((0.09, 0.07, 0.06), center=(x0, 0, z0 - 0.01), albedo=c),
        box((0.06, 0.05, 0.03), center=(x0 - 0.01, 0, z0 - 0.045), albedo=c),
        # NEMA 17 steppers either side, their shafts on the shoulder axis
        box((0.042, 0.04, 0.042), center=(x0 - 0.005, 0.056, z0), albedo=c),
        box((0.042, 0.04, 0.042), center=(x0 - 0.005, -0.056, z0), albedo=c),
        cylinder(0.012, 0.152, center=(x0, 0, z0), axis=1, albedo=JOINT_ALBEDO),
    ])
    lower = Mesh.concatenate([
        oriented_box((-0.012, 0, 0.004), (L + 0.012, 0, 0.004), 0.032, 0.024, c),
        rod((0.0, 0.027, -0.002), (L, 0.027, -0.002), 0.004, c),    # beside
        rod((-0.01, 0.0, -0.024), (L - 0.01, 0.0, -0.024), 0.005, c),  # behind
        cylinder(0.011, 0.05, center=(L, 0, 0), axis=1, albedo=JOINT_ALBEDO),
    ])
    fore = Mesh.concatenate([
        oriented_box((-0.02, 0, 0.012), (F - 0.01, 0, 0.005), 0.028, 0.022, c),
        rod((0.0, 0.0, -0.014), (F, 0.0, -0.014), 0.0035, c),
    ])
    effector = Mesh.concatenate([
        cylinder(0.011, 0.04, axis=1, albedo=JOINT_ALBEDO),
        box((0.046, 0.044, 0.038), center=(0.028, 0, -0.006), albedo=c),  # the motor block
        box((0.02, 0.016, 0.02), center=(fwd - 0.004, 0, -0.03), albedo=c),
        cylinder(0.005, down - 0.058, center=(fwd, 0, -(0.04 + down - 0.018) / 2),
                 albedo=JOINT_ALBEDO),
        cylinder(0.009, 0.012, center=(fwd, 0, -down + 0.006), albedo=(0.12, 0.12, 0.12)),
    ])
    return {"turret": turret, "lower": lower, "fore": fore, "effector": effector}


def random_parts(arm, seed):
    """A seeded random arm around the kinematics (module docstring), link frames, metres."""
    rng = np.random.default_rng([seed, 7])
    s = dict(arm.surface)
    scale = lambda: rng.uniform(0.6, 1.6)  # noqa: E731
    for key in ("lower_arm_width", "lower_arm_thickness", "forearm_width", "forearm_thickness"):
        s[key] *= scale()
    for key in ("turret_radius", "turret_width", "wrist_radius", "effector_radius"):
        s[key] *= rng.uniform(0.8, 1.3)
    albedo = tuple(rng.uniform(0.04, 0.5) * np.ones(3))

    def offset():
        angle, size = rng.uniform(0, 2 * np.pi), rng.uniform(0, 15 * MM)
        return np.array([0.0, size * np.cos(angle), size * np.sin(angle)])

    parts = default_parts(arm, s, albedo=albedo)
    for name in ("lower", "fore"):
        T = np.eye(4)
        T[:3, 3] = offset()
        parts[name] = parts[name].transformed(T)
    L, F = arm.lower_arm, arm.forearm
    fwd, down = arm.effector_forward, arm.effector_down
    if rng.random() < 0.5:  # a gripper instead of the cup: two fingers below the effector
        open_ = rng.uniform(0.012, 0.03)
        fingers = [box((0.012, 0.006, 0.035), center=(fwd, side * open_, -down + 0.0175),
                       albedo=albedo) for side in (-1, 1)]
        parts["effector"] = Mesh.concatenate([parts["effector"], *fingers,
                                              box((0.03, 2 * open_ + 0.01, 0.012),
                                                  center=(fwd, 0, -down + 0.04), albedo=albedo)])
    if rng.random() < 0.6:  # a cable along the arm, loose of the links
        side = rng.choice([-1, 1]) * rng.uniform(0.02, 0.035)
        sag = rng.uniform(-0.02, 0.01)
        parts["lower"] = Mesh.concatenate([parts["lower"], rod((0.01, side, sag), (L, side, sag),
                                                                0.003, JOINT_ALBEDO)])
        parts["fore"] = Mesh.concatenate([parts["fore"], rod((0.0, side, sag), (F * 0.8, side, sag),
                                                              0.003, JOINT_ALBEDO)])
    if rng.random() < 0.6:  # motor blocks at the shoulder and the elbow
        side = rng.choice([-1, 1])
        size = rng.uniform(0.03, 0.045)
        parts["turret"] = Mesh.concatenate([parts["turret"], box(
            (size, size, size), center=(arm.shoulder_offset, side * (s["turret_width"] / 2 + size / 2),
                                        arm.shoulder_height), albedo=albedo)])
        parts["lower"] = Mesh.concatenate([parts["lower"], box(
            (size * 0.8, size * 0.8, size * 0.8),
            center=(L, side * (s["lower_arm_width"] / 2 + size * 0.4), 0), albedo=albedo)])
    return parts


def arm_parts(arm, variant="default", seed=0):
    """The parts of an arm variant (``ARM_VARIANTS``) for ``o3dtrack.sim.scene.ArmSurface``.

    Raises
    ------
    ConfigError
        For a variant other than 'default' of an arm read from a URDF (it has its own meshes).
    """
    if variant != "default" and arm.meshes is not None:
        raise ConfigError(f"--arm-variant {variant} redraws the TOML arm's shapes; an arm read "
                          "from a URDF is drawn with its own meshes")
    if variant == "default":
        return None
    if variant == "detailed":
        return detailed_parts(arm)
    if variant == "random":
        return random_parts(arm, seed)
    raise ValueError(f"unknown arm variant {variant!r}; expected {', '.join(ARM_VARIANTS)}")


def random_rig(seed, cameras=2, *, min_separation_deg=40.0):
    """Cameras placed at random around the arm (module docstring), named left and right (by
    azimuth) for two, cam0, cam1, ... otherwise.

    Returns
    -------
    list of DepthCamera
    """
    rng = np.random.default_rng([seed, 11])
    azimuths = []
    while len(azimuths) < cameras:
        a = rng.uniform(-np.pi, np.pi)
        gaps = [abs((a - b + np.pi) % (2 * np.pi) - np.pi) for b in azimuths]
        if all(g > np.radians(min_separation_deg) for g in gaps):
            azimuths.append(a)
    azimuths.sort()
    names = ["left", "right"] if cameras == 2 else [f"cam{k}" for k in range(cameras)]
    rig = []
    for name, azimuth in zip(names, azimuths):
        distance, height = rng.uniform(0.7, 1.4), rng.uniform(0.2, 0.8)
        position = (distance * np.cos(azimuth), distance * np.sin(azimuth), height)
        target = (rng.uniform(0.05, 0.2), rng.uniform(-0.08, 0.08), rng.uniform(0.05, 0.2))
        T = look_at(position, target)
        roll = np.radians(rng.uniform(-12, 12))
        Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        T[:3, :3] = T[:3, :3] @ Rz  # roll about the viewing axis
        rig.append(DepthCamera(name, T))
    return rig
