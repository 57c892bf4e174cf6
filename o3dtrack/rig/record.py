"""Record a run from cameras and the robot: ``o3dtrack record``.

One thread per camera takes its frames and writes them (rows flushed as they come, so an
interrupted run keeps what it recorded); a logger thread polls the robot's state into every
recording's ``robot_state.csv``; the calling thread drives the arm through the motion. Frames and
robot samples are timed on one host clock from the start of the run (the recording folder's
timestamps, ``docs/formats.md``), a robot sample at the middle of its request and reply.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from o3dtrack.errors import JointLimitError, O3dTrackError, RecordingError, RobotError
from o3dtrack.io.recording import RecordingWriter
from o3dtrack.io.sources import BadFrame, PlaybackSource, RealSenseSource
from o3dtrack.io.uarm import StateLogger, UArm
from o3dtrack.runtime.signals import Terminated, interruption, signals_held
from o3dtrack.sim.realtime import SimCamera
from o3dtrack.sim.render import Renderer
from o3dtrack.sim.scene import ArmSurface, static_scene
from o3dtrack.sim.simulate import default_rig, make_trajectory
from o3dtrack.sim.virtual_arm import VirtualArm, pty_port

#: How close (degrees) the reported state must come to a target for the move to count as done.
ARRIVED_DEG = 0.5


@dataclass
class CameraStats:
    frames: int = 0
    dropped: int = 0
    ended: str | None = None


@dataclass
class RecordReport:
    """What a recording run did.

    Attributes
    ----------
    cameras : dict of str to CameraStats
    seconds : float
    robot_samples : int
    round_trip_ms : tuple (median, 95th percentile) or None
    log_error_deg : tuple (median, 99th percentile, max) or None
        With simulated cameras: the robot log interpolated to the frame times against where the
        virtual arm's links truly were, over all angles and frames.
    ended : str or None
        Why the run stopped before the motion's end (interrupted, the robot, a camera).
    """

    cameras: dict = field(default_factory=dict)
    seconds: float = 0.0
    robot_samples: int = 0
    round_trip_ms: tuple | None = None
    log_error_deg: tuple | None = None
    ended: str | None = None


class LiveCamera:
    """A RealSense camera (``o3dtrack.io.sources.RealSenseSource``) timed on the host clock as
    its frames arrive; a gap in the device's own timestamps longer than 1.5 frames counts the
    frames missing as dropped.

    With ``paced``, a recorded file played back (``PlaybackSource``, which reads as fast as it can)
    becomes a live camera: each frame is held back until its own time since the first frame
    has passed on the host clock, and is timed then.
    """

    def __init__(self, source, fps, *, name=None, paced=False):
        self.source, self.fps, self.paced = source, float(fps), paced
        self.name = name or source.name.replace(":", "-")
        self.cam2robot = None
        self.K, self.width, self.height, self.depth_scale = None, None, None, None
        self.device_name, self.serial_number = "Intel RealSense", source.name.partition(":")[2]
        self._first, self._stream = None, None

    def first_frame(self):
        """Wait for the first frame, which gives the intrinsics the writer needs."""

        self._stream = iter(self.source)
        for frame in self._stream:
            if isinstance(frame, BadFrame):
                continue
            self._first = frame
            self.K, self.depth_scale = frame.K, frame.depth_scale
            self.height, self.width = frame.depth.shape
            return
        raise RecordingError(f"{self.source.name}: no frame came "
                             f"({self.source.ended or 'the stream ended'})")

    def frames(self, stop, clock, t0, stats):

        last, start = None, None
        stream = self._stream if self._stream is not None else iter(self.source)
        pending = [self._first] if self._first is not None else []
        while not stop.is_set():
            frame = pending.pop() if pending else next(stream, None)
            if frame is None:
                stats.ended = self.source.ended or f"{self.source.name}: the stream ended"
                return
            if isinstance(frame, BadFrame):
                stats.dropped += 1
                continue
            if self.paced:
                start = (clock(), frame.timestamp) if start is None else start
                stop.wait(max(0.0, start[0] + frame.timestamp - start[1] - clock()))
            now = clock() - t0
            if frame.arrived is not None and not self.paced:
                # a frame that waited in the camera's queue is timed when it arrived
                now -= max(0.0, time.monotonic() - frame.arrived)
            if last is not None and frame.timestamp - last > 1.5 / self.fps:
                stats.dropped += int(round((frame.timestamp - last) * self.fps)) - 1
            last = frame.timestamp
            yield now, frame.color, frame.depth, None


class Recorder:
    """Cameras and a robot recording into ``out/<camera name>``.

    Parameters
    ----------
    out : Path
    cameras : list of SimCamera or LiveCamera
    robot : o3dtrack.io.uarm.UArm
    arm : o3dtrack.arm.model.ArmModel
        Every target is checked against its limits before it is sent.
    rate_hz : float
        Robot state polls per second.
    speed_mm_s : float
        The tool's speed between targets.
    clock : callable
    """

    def __init__(self, out, cameras, robot, arm, *, rate_hz=25.0, speed_mm_s=60.0,
                 clock=time.monotonic):
        self.out, self.cameras, self.robot, self.arm = out, cameras, robot, arm
        self.rate_hz, self.speed, self.clock = rate_hz, float(speed_mm_s), clock
        self.report = RecordReport(cameras={c.name: CameraStats() for c in cameras})
        self.writers, self._locks = {}, {}
        self._stop = threading.Event()
        self._threads = []
        self.logger = None
        self.t0 = None
        self.samples = []  # (time from t0, reported angles in degrees)

    # ------------------------------------------------------------------ set up, tear down
    def start(self):
        """Open a writer per camera and start the robot log and the capture threads; what
        started is stopped and closed again if the start is cut short (a signal, an error)."""
        try:
            for camera in self.cameras:
                if isinstance(camera, LiveCamera):
                    camera.first_frame()
                folder = self.out / camera.name
                writer = RecordingWriter(folder, camera.K, camera.width, camera.height,
                                         depth_scale=camera.depth_scale, fps=camera.fps,
                                         device_name=camera.device_name,
                                         serial_number=camera.serial_number, background=True)
                if camera.cam2robot is not None:
                    writer.write_camera_pose(camera.cam2robot)
                self.writers[camera.name], self._locks[camera.name] = writer, threading.Lock()
            self.t0 = self.clock()
            # a signal inside Thread.start leaves a thread running that close() does not know of
            with signals_held():
                self.logger = StateLogger(self.robot, self._write_state,
                                          rate_hz=self.rate_hz).start()
                for camera in self.cameras:
                    thread = threading.Thread(target=self._capture, args=(camera,), daemon=True,
                                              name=f"camera-{camera.name}")
                    thread.start()
                    self._threads.append(thread)
        except BaseException:
            self.close()
            raise
        return self

    def close(self):
        """Stop the cameras and the log and close every file; what was written stays."""
        self._stop.set()
        for thread in self._threads:
            thread.join()
        if self.logger is not None:
            self.logger.stop()
            trips = np.asarray(self.logger.round_trips) * 1000
            self.report.robot_samples = len(trips)
            if len(trips):
                self.report.round_trip_ms = (float(np.median(trips)),
                                             float(np.percentile(trips, 95)))
        errors = []
        for name, writer in self.writers.items():
            try:
                writer.close()
            except (OSError, ValueError) as exc:
                errors.append(f"{name}: {exc}")
        self.report.seconds = self.clock() - (self.t0 or self.clock())
        self.report.log_error_deg = self._log_error()
        if errors and self.report.ended is None:
            self.report.ended = "; ".join(errors)

    def _log_error(self):
        truth = np.array([row for c in self.cameras for row in getattr(c, "truth", [])])
        log = np.array(self.samples)
        if len(truth) == 0 or len(log) < 2:
            return None
        inside = (truth[:, 0] >= log[0, 0]) & (truth[:, 0] <= log[-1, 0])
        if not inside.any():
            return None
        truth = truth[inside]
        error = np.abs(np.stack([np.interp(truth[:, 0], log[:, 0], log[:, j + 1])
                                 for j in range(3)], axis=1) - truth[:, 1:])
        return float(np.median(error)), float(np.percentile(error, 99)), float(error.max())

    def _write_state(self, sample):
        self.samples.append((sample.time - self.t0, *sample.angles_deg))
        for name, writer in self.writers.items():
            with self._locks[name]:
                writer.write_state(sample.time - self.t0, sample.angles_deg)

    def _capture(self, camera):
        stats = self.report.cameras[camera.name]
        writer, lock = self.writers[camera.name], self._locks[camera.name]
        try:
            for stamp, color, depth, mask in camera.frames(self._stop, self.clock, self.t0, stats):
                with lock:
                    writer.write_frame(color, depth, stamp, mask=mask)
                stats.frames += 1
        except (OSError, ValueError, O3dTrackError) as exc:  # a full disk, a camera gone
            stats.ended = f"{camera.name}: {exc}"
        if stats.ended is not None:
            self._stop.set()

    # ------------------------------------------------------------------ state
    @property
    def problem(self):
        """Why the run cannot go on (a camera or the robot), or None."""
        for stats in self.report.cameras.values():
            if stats.ended is not None:
                return stats.ended
        if self.logger is not None and self.logger.error is not None:
            return str(self.logger.error)
        return None

    def state_deg(self):
        """The latest reported state, degrees (3,), or None."""
        latest = self.logger.latest if self.logger is not None else None
        return None if latest is None else latest.angles_deg

    def _check(self):
        problem = self.problem
        if problem is not None:
            raise RecordingError(problem)

    # ------------------------------------------------------------------ motion
    def go(self, angles_deg, *, timeout=None, until=np.inf):
        """Move the tool to the pose ``angles_deg`` (B, L, R) and wait until the robot reports
        it there, or until the clock reaches ``until``.

        Returns
        -------
        bool
            True if the arm got there, False if ``until`` came first (the arm is still moving).

        Raises
        ------
        JointLimitError
            If the pose is outside the arm's limits (nothing is sent).
        RecordingError
            If a camera or the robot failed, or the arm did not get there in time.
        """
        target = np.asarray(angles_deg, float)
        self.arm.check_angles(np.radians(target))
        self._check()
        tool = self.arm.tool_from_angles(np.radians(target)) * 1000
        start = self.state_deg()
        # mm to go; before the first report, as far as the arm can reach across
        distance = 300.0 if start is None else np.linalg.norm(
            tool - self.arm.tool_from_angles(np.radians(start)) * 1000)
        sent = self.clock()
        self.robot.move_tool(tool, self.speed * 60)
        timeout = timeout or (5.0 + 3 * distance / self.speed)
        cut = until < sent + timeout
        arrived = self.logger.wait_for(
            lambda s: s.time > sent and np.all(np.abs(s.angles_deg - target) < ARRIVED_DEG),
            max(until - sent, 0.0) if cut else timeout)
        self._check()
        if not arrived and cut:
            return False
        if not arrived:
            now = self.state_deg()
            raise RecordingError(f"the arm did not reach {np.round(target, 2).tolist()} deg within "
                                 f"{timeout:.0f} s (it reports {np.round(now, 2).tolist()}): "
                                 "blocked, or its steps lost?")
        return True

    def dwell(self, seconds):
        """Stay still for ``seconds`` (recording goes on)."""
        end = self.clock() + seconds
        while self.clock() < end:
            self._check()
            self._stop.wait(min(0.1, max(end - self.clock(), 0)))
        self._check()

    def halt(self):
        """Stop the arm where it is: its joints sent to the state it last reported."""
        state = self.state_deg()
        if state is None:
            return
        for joint, angle in enumerate(state):
            try:
                self.robot.turn(joint, angle)
            except RobotError:
                return


def motion_targets(kind, arm, *, poses_deg=None, toward_deg=60.0):
    """The targets (k, 3) degrees that ``simulate --trajectory KIND`` passes through, in order:
    the same motion for a real training run and a simulated one. Every target is checked
    against the limits here, and an unreachable one refused with its numbers."""

    motion = make_trajectory(kind, arm, pose_deg=poses_deg, toward_deg=toward_deg)
    knots = motion.knots
    if motion.space == "tool":
        try:
            knots = arm.angles_from_tool(knots)
        except JointLimitError as exc:
            raise JointLimitError(f"a target of the {kind} motion is out of reach: {exc}") from None
    targets = np.degrees(knots)
    keep = np.concatenate([[True], np.any(np.abs(np.diff(targets, axis=0)) > 1e-6, axis=1)])
    targets = targets[keep]
    arm.check_angles(np.radians(targets))
    return targets


def open_camera(spec, *, virtual=None, arm=None, fps=6.0, seed=0, clutter=6):
    """The camera named ``spec``: ``realsense[:SERIAL]``, ``FILE.db3`` (a recording played back
    through the RealSense SDK as a live camera, in real time) or ``sim:NAME`` (a camera of the
    simulator's default rig drawing ``virtual``, the in-process virtual arm)."""
    text = str(spec)
    if text.startswith("sim:"):

        if virtual is None:
            raise RecordingError(f"{text}: a simulated camera draws the virtual arm; use "
                                 "--robot virtual")
        rig = {c.name: c for c in default_rig()}
        name = text.partition(":")[2]
        if name not in rig:
            raise RecordingError(f"{text}: the simulator's rig has cameras {', '.join(rig)}")
        scene = static_scene(0, clutter, [c.cam2robot[:3, 3] for c in rig.values()])
        return SimCamera(rig[name], virtual, Renderer(ArmSurface(arm), scene), fps=fps, seed=seed)
    if text == "realsense" or text.startswith("realsense:"):

        serial = text.partition(":")[2] or None
        return LiveCamera(RealSenseSource(serial, fps=int(fps)), fps, name=serial or "realsense")
    if text.lower().endswith((".db3", ".bag")):  # a recorded camera played back as a live one
        from pathlib import Path

        return LiveCamera(PlaybackSource(text), fps, name=Path(text).stem, paced=True)
    raise RecordingError(f"unknown camera {text!r}: expected realsense[:SERIAL], FILE.db3, "
                         "FILE.bag or sim:left|right")


def record_run(out, camera_specs, robot_spec, arm, kind, *, names=None, poses_deg=None, hold_s=5.0,
               duration=None, fps=6.0, rate_hz=25.0, speed_mm_s=60.0, progress=None):
    """Record ``kind`` (a ``simulate`` motion, or 'free': the motors released and the arm moved
    by hand) from the cameras into ``out/<camera>``, driving the robot at ``robot_spec``: a
    serial port, or 'virtual' (or a ``VirtualArm``): the simulated uArm on a pseudo-terminal in
    this process, driven through the same serial code.

    Parameters
    ----------
    names : list of str or None
        Each camera's folder name (default: its serial number, the .db3's name, the simulated
        camera's name).
    duration : float or None, seconds
        Stop after this long (the motion's start; for 'free', how long to record).
    progress : callable(done, total, state_deg, report) or None
        Called after each target reached (and about once a second in 'free').

    Returns
    -------
    RecordReport
        ``ended`` says why the run stopped early, if it did; everything recorded stays.
    """
    from contextlib import ExitStack
    from pathlib import Path

    out = Path(out)
    targets = None if kind == "free" else motion_targets(kind, arm, poses_deg=poses_deg)
    with ExitStack() as stack:

        virtual = robot_spec if isinstance(robot_spec, VirtualArm) else None
        if robot_spec == "virtual":
            virtual = VirtualArm(arm, start_deg=np.degrees(arm.reference_poses[0]))
        port = robot_spec if virtual is None else stack.enter_context(pty_port(virtual))
        robot = stack.enter_context(UArm.open(port))
        cameras = [open_camera(spec, virtual=virtual, arm=arm, fps=fps, seed=k)
                   for k, spec in enumerate(camera_specs)]
        for camera, name in zip(cameras, names or []):
            camera.name = name
        taken = [c.name for c in cameras]
        if len(set(taken)) != len(taken):
            raise RecordingError(f"two cameras would record into one folder ({', '.join(taken)}); "
                                 "name them apart with --name")
        recorder = Recorder(out, cameras, robot, arm, rate_hz=rate_hz, speed_mm_s=speed_mm_s)
        recorder.start()
        end = np.inf if duration is None else recorder.t0 + duration
        try:
            if kind == "free":
                robot.detach()
                while recorder.clock() < end:
                    recorder.dwell(min(1.0, end - recorder.clock()))
                    if progress is not None:
                        progress(None, None, recorder.state_deg(), recorder.report)
            else:
                for k, target in enumerate(targets):
                    # the duration ends the run where it falls, mid-move or mid-hold
                    if not recorder.go(target, until=end):
                        recorder.halt()
                        break
                    if kind == "hold":
                        recorder.dwell(min(hold_s, max(end - recorder.clock(), 0.0)))
                    if progress is not None:
                        progress(k + 1, len(targets), recorder.state_deg(), recorder.report)
                    if recorder.clock() >= end:
                        break
        except (RecordingError, RobotError) as exc:
            recorder.report.ended = str(exc)
            recorder.halt()
        except BaseException as exc:
            # Ctrl-C or SIGTERM; one that lands in compiled code (the renderer) comes as that
            # code's error, with the signal as its cause
            stop = interruption(exc)
            if stop is None:
                raise
            recorder.report.ended = "terminated" if isinstance(stop, Terminated) else "interrupted"
            recorder.halt()
        finally:
            recorder.close()
            if kind == "free":
                try:
                    robot.attach()
                except RobotError:
                    pass
    return recorder.report
