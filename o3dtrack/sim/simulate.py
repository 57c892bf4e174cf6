"""``o3dtrack simulate``: write one recording folder per simulated camera (its files as the docs'
file formats page, ``docs/formats.md``, describes them)."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from o3dtrack.arm.model import azimuth_deg
from o3dtrack.errors import RecordingError
from o3dtrack.io.recording import RecordingWriter
from o3dtrack.sim import trajectory as trajectories
from o3dtrack.sim.camera import D435_HEIGHT, D435_MODES, D435_WIDTH, DepthCamera, NoiseModel, d435_K, look_at
from o3dtrack.sim.render import Renderer
from o3dtrack.sim.scene import ArmSurface, static_scene
from o3dtrack.sim.variants import RIGS, arm_parts, random_rig

LOG_PERIOD = 0.2  # seconds: the robot API's log rate, 5 Hz


def default_rig(distance=0.95, separation_deg=60.0, height=0.45, target=(0.15, 0.0, 0.1)):
    """The paper's two cameras, about 1 m from the robot and ``separation_deg`` apart.

    Seen from behind the cameras, 'left' stands at azimuth B = 90 - separation/2 degrees (toward -y)
    and 'right' at B = 90 + separation/2; both look at ``target`` (metres, robot frame).
    """
    cameras = []
    for name, sign in (("left", -1), ("right", 1)):
        theta = np.radians(sign * separation_deg / 2)
        position = (distance * np.cos(theta), distance * np.sin(theta), height)
        cameras.append(DepthCamera(name, look_at(position, target)))
    return cameras


def make_rig(kind="default", seed=0):
    """The cameras of a rig kind (``o3dtrack.sim.variants.RIGS``)."""
    if kind == "default":
        return default_rig()
    if kind == "random":
        return random_rig(seed)
    raise ValueError(f"unknown rig {kind!r}; expected {', '.join(RIGS)}")


@dataclass
class SimulationReport:
    frames: int
    cameras: list
    seconds: float
    render_seconds: dict = field(default_factory=dict)

    @property
    def frames_per_second(self):
        """Frames written per second per camera, all work included."""
        return self.frames * len(self.cameras) / self.seconds


def make_trajectory(kind, arm, *, duration=None, speed=1.0, pose_deg=None, fps=6.0,
                    toward_deg=60.0, motion_seed=0):
    """The named motion with its default length (the paper's runs at ``fps``), played ``speed``
    times faster, unless ``duration`` (seconds) is given.

    ``pose_deg`` is one (B, L, R) pose or a list of them, for 'hold' (default: the arm's
    calibration poses); ``motion_seed`` draws the poses of 'wander'.
    """
    poses = np.degrees(arm.reference_poses) if pose_deg is None else np.atleast_2d(pose_deg)
    frames = {"grid": trajectories.GRID_FRAMES, "squares": trajectories.SQUARES_FRAMES,
              "wander": trajectories.WANDER_FRAMES,
              "hold": trajectories.HOLD_FRAMES * (len(poses) + (len(poses) - 1) / 2)}
    if kind not in frames:
        raise ValueError(f"unknown trajectory {kind!r}; expected grid, squares, wander or hold")
    if not speed > 0:
        raise ValueError(f"Expected a speed > 0, got {speed}")
    duration = frames[kind] / fps / speed if duration is None else duration
    if kind == "grid":
        return trajectories.grid(arm, duration)
    if kind == "squares":
        return trajectories.squares(arm, duration, toward_deg=toward_deg)
    if kind == "wander":
        # the motion at speed 1 for its whole length, then played faster
        motion = trajectories.wander(arm, duration * speed, seed=motion_seed)
        return replace(motion, times=motion.times / speed)
    return trajectories.hold(arm, duration, poses)


def simulate(out, trajectory, *, frames=None, fps=6.0, cameras=None, noise=None, seed=0,
             scene_seed=0, clutter=6, surface=None, progress=None):
    """Render ``trajectory`` from each camera into ``out/<camera name>``.

    Parameters
    ----------
    out : str or Path
    trajectory : o3dtrack.sim.trajectory.Trajectory
    frames : int, optional
        Number of frames; by default the whole trajectory at ``fps``.
    cameras : list of DepthCamera, optional
        Defaults to :func:`default_rig`.
    noise : NoiseModel, optional
        Defaults to the D435 model.
    seed : int
        Seeds the noise and the clock jitter: same seeds, same files.
    scene_seed : int
        Seeds the clutter layout: runs of the same rig (training, test, calibration) share it.
    surface : o3dtrack.sim.scene.ArmSurface, optional
        The arm's shape (default: the arm description's plain boxes and cylinders).
    progress : callable, optional
        Called with the number of frames done after each frame.

    Returns
    -------
    SimulationReport
    """
    out = Path(out)
    cameras = default_rig() if cameras is None else cameras
    noise = NoiseModel() if noise is None else noise
    arm = trajectory.arm
    frames = int(round(trajectory.duration * fps)) + 1 if frames is None else int(frames)
    if frames < 1:
        raise ValueError(f"Expected at least one frame, got {frames}")
    surface = ArmSurface(arm) if surface is None else surface
    renderer = Renderer(surface, static_scene(scene_seed, clutter,
                                              [c.cam2robot[:3, 3] for c in cameras]))
    writers, rngs, clocks = [], [], []
    for k, camera in enumerate(cameras):
        rng = np.random.default_rng([seed, k])
        # each camera has its own clock offset and a little jitter per frame, as real devices do
        stamps = 0.05 + 0.01 * k + np.arange(frames) / fps + rng.uniform(-1e-3, 1e-3, frames)
        writer = RecordingWriter(out / camera.name, camera.K, camera.width, camera.height,
                                 fps=fps, device_name="Intel RealSense D435 (o3dtrack simulator)",
                                 serial_number=f"sim-{camera.name}", background=True)
        writer.write_camera_pose(camera.cam2robot)
        _write_log(writer, trajectory, stamps[-1] + LOG_PERIOD, rng)
        writers.append(writer)
        rngs.append(rng)
        clocks.append(stamps)
    render_seconds = {c.name: 0.0 for c in cameras}
    start = time.perf_counter()
    try:
        for i in range(frames):
            for camera, writer, rng, stamps in zip(cameras, writers, rngs, clocks):
                t0 = time.perf_counter()
                angles = trajectory.angles_at(stamps[i])[0]
                color, depth, mask = renderer.render(camera, angles, noise=noise, rng=rng,
                                                     timestamp=stamps[i])
                render_seconds[camera.name] += time.perf_counter() - t0
                writer.write_frame(color, depth, stamps[i], mask=mask)
            if progress is not None:
                progress(i + 1)
    finally:
        for writer in writers:
            writer.close()
    return SimulationReport(frames, [c.name for c in cameras], time.perf_counter() - start,
                            render_seconds)


def simulate_run(out, kind, arm, *, pose_deg=None, frames=None, speed=1.0, fps=6.0,
                 motion_seed=0, noise="d435", cameras=("left", "right"), clutter=6, seed=0, scene_seed=0,
                 arm_variant="default", variant_seed=0, rig="default", rig_seed=0,
                 size=(D435_WIDTH, D435_HEIGHT), overwrite=False, progress=None):
    """Simulate one named run of the default rig: ``simulate --trajectory KIND``.

    Parameters
    ----------
    out : str or Path
        Gets one recording per camera, ``out/<camera>``.
    kind : {'grid', 'squares', 'hold'}
    arm : o3dtrack.arm.model.ArmModel
    pose_deg : list of (3,) or None
        The poses of a 'hold' run, degrees (default: the arm's reference poses).
    frames : int or None
        The first ``frames`` frames of the motion (default: all of it).
    speed : float
        Play the motion this many times faster.
    motion_seed : int
        Draws the poses of a 'wander' run.
    noise : {'d435', 'none'}
    cameras : sequence of str
        Names of the rig's cameras to render.
    arm_variant : {'default', 'detailed', 'random'}
        The arm's shape (``o3dtrack.sim.variants``); ``variant_seed`` seeds the random one. An
        arm from a URDF has its own meshes and only 'default'.
    rig : {'default', 'random'}
        The paper's two cameras, or two placed at random (seeded by ``rig_seed``).
    size : (int, int)
        The depth image's width and height: one of ``o3dtrack.sim.camera.D435_MODES``.
    overwrite : bool
        Replace recordings already there (folders with an intrinsic.json only).
    progress : callable(done, total) or None

    Returns
    -------
    SimulationReport
    """
    size = tuple(int(v) for v in size)
    if size not in D435_MODES:
        raise RecordingError(f"no D435 depth mode of {size[0]}x{size[1]} (simulated: "
                             + ", ".join(f"{w}x{h}" for w, h in D435_MODES) + ")")
    surface = ArmSurface(arm, arm_parts(arm, arm_variant, variant_seed))
    rig = {c.name: c if size == (c.width, c.height) else
           DepthCamera(c.name, c.cam2robot, d435_K(*size, fx=D435_MODES[size]), *size, c.baseline)
           for c in make_rig(rig, rig_seed)}
    unknown = [n for n in cameras if n not in rig]
    if unknown or not cameras:
        raise RecordingError(f"unknown camera {', '.join(unknown) or '(none)'}: the rig has "
                             f"{', '.join(rig)}")
    out = Path(out)
    for name in cameras:
        folder = out / name
        if overwrite and folder.exists():
            if not (folder / "intrinsic.json").is_file():
                raise RecordingError(f"{folder} is not a recording; not replacing it")
            shutil.rmtree(folder)
    # squares drawn toward the first camera, as near it as the other squares let the moves
    # between them stay within the arm's reach
    toward = float(np.clip(azimuth_deg(next(iter(rig.values()))), 60.0, 160.0))
    motion = make_trajectory(kind, arm, speed=speed, pose_deg=pose_deg, fps=fps, toward_deg=toward,
                             motion_seed=motion_seed)
    total = frames or int(round(motion.duration * fps)) + 1
    return simulate(out, motion, frames=total, fps=fps, cameras=[rig[n] for n in cameras],
                    noise=NoiseModel.from_name(noise), seed=seed, scene_seed=scene_seed,
                    clutter=clutter, surface=surface,
                    progress=None if progress is None else (lambda done: progress(done, total)))


def _write_log(writer, trajectory, end, rng):
    """The robot API log: angles in degrees every LOG_PERIOD seconds on the robot's own clock."""
    times = np.arange(0.0, end + LOG_PERIOD, LOG_PERIOD) + rng.uniform(-2e-3, 2e-3)
    angles = np.degrees(trajectory.angles_at(times))
    for t, a in zip(times, angles):
        writer.write_state(t, a)
