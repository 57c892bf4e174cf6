"""The virtual rig run live for the monitor: the simulated uArm going through a motion of its own
(as a real arm runs its controller's program), with faults put in at given times, and the
simulator's cameras drawing it as sources for the tracker.

``o3dtrack monitor sim:left --robot virtual ...`` watches it: the robot's state comes over the
pseudo-terminal through the same serial code as a real uArm's, the frames from the cameras in
real time, so the whole chain runs as it would on the rig.
"""

from __future__ import annotations

import queue
import re
import threading
import time
from dataclasses import dataclass

import numpy as np

from o3dtrack.errors import RecordingError
from o3dtrack.io.recording import Frame
from o3dtrack.io.sources import Source
from o3dtrack.rig.record import CameraStats, motion_targets, open_camera
from o3dtrack.sim.virtual_arm import VirtualArm, pty_port

#: Frames a simulated camera holds while the tracker is busy (the oldest go first).
SIM_QUEUE = 2

JOINTS = "BLR"


@dataclass(frozen=True)
class Fault:
    """A fault put into the virtual arm ``at_s`` seconds after its motion starts.

    ``kind`` 'collision': the links stop where they are while the motors go on, and report
    they did. 'slip': ``joint``'s link falls ``deg`` behind its motor (lost steps)."""

    kind: str
    at_s: float
    joint: int | None = None
    deg: float = 0.0

    @classmethod
    def parse(cls, text):
        """``collision@SECONDS`` or ``slip:JOINT:DEG@SECONDS`` (JOINT one of B, L, R)."""
        match = re.fullmatch(r"\s*(collision|slip:([BLRblr]):(-?[0-9.]+))@([0-9.]+)\s*", text)
        if match is None:
            raise ValueError(f"{text!r}: expected collision@SECONDS or slip:JOINT:DEG@SECONDS, "
                             "JOINT one of B, L, R (slip:L:3@10)")
        at = float(match.group(4))
        if match.group(1) == "collision":
            return cls("collision", at)
        return cls("slip", at, JOINTS.index(match.group(2).upper()), float(match.group(3)))

    def describe(self):
        what = "collision" if self.kind == "collision" else \
            f"slip of {self.deg:g} deg in {JOINTS[self.joint]}"
        return f"{what} at {self.at_s:g} s"


class Program:
    """The virtual arm going through ``targets`` (k, 3) degrees in turn at ``speed_mm_s`` of the
    tool, staying ``dwell_s`` at each, on a thread, and putting in ``faults`` on the way; ``done``
    is set when it has been through them (or was stopped)."""

    def __init__(self, virtual, targets, *, speed_mm_s=60.0, dwell_s=0.0, faults=(), log=None):
        self.virtual, self.targets = virtual, np.asarray(targets, float)
        self.speed, self.dwell = float(speed_mm_s) / 1000.0, float(dwell_s)
        self.faults = sorted(faults, key=lambda f: f.at_s)
        self.log = log or (lambda line: None)
        self.done, self._stop = threading.Event(), threading.Event()
        self.started = None
        self._thread = threading.Thread(target=self._run, name="virtual-arm-program", daemon=True)

    def start(self, t0=None):
        """Start the motion; the faults' times count from ``t0`` (the arm's clock; now)."""
        self.started = self.virtual.clock() if t0 is None else float(t0)
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        self._thread.join()

    def _wait(self, until):
        """Wait until the arm's clock reaches ``until``, putting in the faults due meanwhile;
        False once stopped."""
        while True:
            now = self.virtual.clock()
            due = [f for f in self.faults if self.started + f.at_s <= now]
            for fault in due:
                self.virtual.fault(fault.kind, joint=fault.joint, deg=fault.deg)
                self.log(f"virtual arm: {fault.describe()}")
                self.faults.remove(fault)
            if now >= until:
                return not self._stop.is_set()
            step = until - now
            if self.faults:
                step = min(step, max(self.started + self.faults[0].at_s - now, 0.0))
            if self._stop.wait(min(step, 0.05)):
                return False

    def _run(self):
        arm, virtual = self.virtual.arm, self.virtual
        try:
            for target in self.targets:
                here = arm.tool_from_angles(np.radians(virtual.motor_deg()))
                there = arm.tool_from_angles(np.radians(target))
                virtual.move_to(target, np.linalg.norm(there - here) / self.speed)
                if not self._wait(virtual.moving_until() + self.dwell):
                    return
            # the faults still due, on an arm that stands
            if self.faults:
                self._wait(self.started + self.faults[-1].at_s)
        finally:
            self.done.set()


class SimSource(Source):
    """A simulated camera (``o3dtrack.sim.realtime.SimCamera``) as a live source: its frames drawn in
    real time on a thread, the newest ``SIM_QUEUE`` held while the tracker is busy, until
    ``done`` is set (the arm's motion over)."""

    live = True

    def __init__(self, camera, done, *, name=None):
        super().__init__(name or f"sim:{camera.name}")
        self.camera, self._done = camera, done
        self._frames = queue.Queue(maxsize=SIM_QUEUE)
        self._stop = threading.Event()
        self._thread = None

    def start(self, t0):
        """Start drawing, the frames timed from ``t0`` (``time.monotonic``)."""
        self._thread = threading.Thread(target=self._draw, args=(t0,), name=f"{self.name}-frames",
                                        daemon=True)
        self._thread.start()
        return self

    def __str__(self):
        return self.name

    def _put(self, item):
        while True:
            try:
                self._frames.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._frames.get_nowait()  # the oldest frame goes: a live camera's queue
                except queue.Empty:
                    pass

    def _draw(self, t0):

        stats = CameraStats()
        try:
            frames = self.camera.frames(self._stop, time.monotonic, t0, stats)
            for index, (stamp, color, depth, _) in enumerate(frames):
                # taken at its time, however long the drawing took: a camera's frame arrives
                # within a few ms of its exposure
                self._put(Frame(index, stamp, color, depth, self.camera.K,
                                self.camera.depth_scale, arrived=t0 + stamp))
                if self._done.is_set():
                    self.ended = "the virtual arm's motion is over"
                    break
        except Exception as exc:  # noqa: BLE001 - the stream ends with its reason, in one line
            self.ended = f"{self.name}: {type(exc).__name__}: {exc}"
        finally:
            self._put(None)

    def __iter__(self):
        while True:
            item = self._frames.get()
            if item is None:
                return
            yield item

    def close(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


def virtual_rig(stack, specs, arm, *, motion="squares", speed_mm_s=60.0, hold_s=5.0, faults=(),
                fps=6.0, log=None):
    """The virtual arm on a pseudo-terminal going through ``motion`` (a ``simulate``
    trajectory's targets, staying ``hold_s`` in each pose of 'hold'), with ``faults``, and a live
    source per ``sim:NAME`` of ``specs`` drawing it; the frames' times and the faults' count
    from the motion's start. Everything closes with ``stack``. Returns the port's path and the
    sources."""

    bad = [str(s) for s in specs if not str(s).startswith("sim:")]
    if bad:
        raise RecordingError(f"{', '.join(bad)}: the virtual arm is drawn by the simulator's "
                             "cameras only (sim:left, sim:right)")
    targets = motion_targets(motion, arm)
    virtual = VirtualArm(arm, start_deg=targets[0])
    port = stack.enter_context(pty_port(virtual))
    program = Program(virtual, targets, speed_mm_s=speed_mm_s, faults=faults, log=log,
                      dwell_s=hold_s if motion == "hold" else 0.0)
    sources = [stack.enter_context(SimSource(open_camera(spec, virtual=virtual, arm=arm, fps=fps,
                                                         seed=k), program.done))
               for k, spec in enumerate(specs)]
    t0 = virtual.clock()
    program.start(t0)
    stack.callback(program.stop)
    for source in sources:
        source.start(t0)
    return port, sources
