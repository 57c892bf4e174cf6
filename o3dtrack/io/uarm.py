"""The uArm Swift Pro over its serial port (the few commands o3dtrack sends), and a log of its
state.

Every command goes out numbered (``#n P2200``) and waits for its own reply (``$n ok ...`` or
``$n E<code> ...``); event lines (``@...``) are kept apart, replies to commands that timed out
earlier are skipped, and anything else is counted as garbage, so that a wrong device on the port
ends in a message that says so rather than in a hang.
"""

from __future__ import annotations

import collections
import re
import threading
import time
from dataclasses import dataclass

import numpy as np

from o3dtrack.errors import RobotError

BAUD = 115200
#: The firmware's error codes (uArm Swift Pro developer guide).
ERRORS = {20: "no such command", 21: "bad parameter", 22: "out of range",
          23: "command buffer full", 24: "power lost", 25: "operation failed"}
_STATE = re.compile(r"B(-?\d+(?:\.\d*)?)\s+L(-?\d+(?:\.\d*)?)\s+R(-?\d+(?:\.\d*)?)")


@dataclass(frozen=True)
class StateSample:
    """One answer to ``P2200``.

    Attributes
    ----------
    time : float, seconds
        The middle of the request and its reply, on the host clock.
    angles_deg : ndarray, shape (3,)
        (B, L, R) as the robot reported them.
    round_trip : float, seconds
    """

    time: float
    angles_deg: np.ndarray
    round_trip: float


class UArm:
    """A uArm on an open port.

    Parameters
    ----------
    port : serial.Serial or file-like
        Anything with ``write(bytes)``, ``readline() -> bytes`` (returning b"" when nothing came
        within its own short timeout) and ``close()``.
    timeout : float, seconds
        How long a command waits for its reply.
    clock : callable
        The host clock the samples are timed on (the cameras' clock).
    name : str
        How messages name the robot (its port).
    """

    def __init__(self, port, *, timeout=1.0, clock=time.monotonic, name="the robot"):
        self._port, self.timeout, self.clock, self.name = port, float(timeout), clock, name
        self._lock = threading.Lock()
        self._number = 0
        self.events = collections.deque(maxlen=200)

    @classmethod
    def open(cls, path, **kwargs):
        """Open the robot's serial port (115200 baud, 8-N-1)."""
        try:
            import serial
        except ImportError:
            raise RobotError("the robot's serial port needs pyserial: pip install "
                             "'o3dtrack[robot]'") from None
        try:
            port = serial.Serial(str(path), BAUD, bytesize=8, parity="N", stopbits=1,
                                 timeout=0.02, write_timeout=1.0)
        except (serial.SerialException, OSError) as exc:
            hint = (" (on Linux, join the port's group: sudo usermod -aG dialout $USER, then log "
                    "in again)" if "ermission" in str(exc) else "")
            raise RobotError(f"{path}: cannot open the robot's serial port: {exc}{hint}") from None
        return cls(port, name=str(path), **kwargs)

    def close(self):
        self._port.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ commands
    def command(self, text, *, timeout=None):
        """Send one command and return what follows ``ok`` in its reply.

        Raises
        ------
        RobotError
            If the robot answers with an error code, or not within ``timeout`` (saying what it
            sent instead, if anything).
        """
        timeout = self.timeout if timeout is None else float(timeout)
        with self._lock:
            self._number += 1
            tag = f"${self._number} "
            try:
                self._port.write(f"#{self._number} {text}\n".encode("ascii"))
            except Exception as exc:  # pyserial raises SerialException, SerialTimeoutException or OSError
                raise RobotError(f"{self.name}: cannot write to the robot: {exc}") from None
            deadline = self.clock() + timeout
            garbage = None
            while self.clock() < deadline:
                try:
                    raw = self._port.readline()
                except Exception as exc:  # as above: the port went away
                    raise RobotError(f"{self.name}: cannot read from the robot: {exc}") from None
                line = raw.decode("ascii", "replace").strip()
                if not line:
                    continue
                if line.startswith("@"):
                    self.events.append(line)
                elif line.startswith(tag):
                    return self._reply(text, line[len(tag):].strip())
                elif not line.startswith("$"):  # a late reply to an earlier command is skipped
                    garbage = line
        said = (f"; it sent {garbage[:60]!r}, which is not the uArm's protocol (is this port the "
                "uArm?)") if garbage is not None else ""
        raise RobotError(f"{self.name}: no reply to {text!r} within {timeout:g} s{said}")

    def _reply(self, text, body):
        if body.startswith("ok"):
            return body[2:].strip()
        match = re.match(r"E(\d+)", body)
        if match:
            code = int(match.group(1))
            raise RobotError(f"{self.name}: the robot refused {text!r}: E{code} "
                             f"({ERRORS.get(code, 'unknown error')})")
        raise RobotError(f"{self.name}: unexpected reply to {text!r}: {body[:60]!r}")

    def state(self):
        """The joint state now (``P2200``), timed on the host clock: a :class:`StateSample`."""
        start = self.clock()
        body = self.command("P2200")
        end = self.clock()
        match = _STATE.search(body)
        if match is None:
            raise RobotError(f"{self.name}: unexpected reply to 'P2200': {body[:60]!r}")
        return StateSample((start + end) / 2, np.array([float(g) for g in match.groups()]),
                           end - start)

    def turn(self, joint, angle_deg):
        """Turn joint 0, 1 or 2 (B, L, R) to an angle (``G2202``); returns once it is queued."""
        self.command(f"G2202 N{int(joint)} V{float(angle_deg):.2f}")

    def move_tool(self, xyz_mm, speed_mm_min):
        """Move the tool P4 to a point of the robot frame (``G0``), at a speed."""
        x, y, z = (float(v) for v in xyz_mm)
        self.command(f"G0 X{x:.2f} Y{y:.2f} Z{z:.2f} F{float(speed_mm_min):.0f}")

    def detach(self):
        """Release the motors so that the arm moves by hand (``M2019``)."""
        self.command("M2019")

    def attach(self):
        """Hold the arm with its motors again (``M17``)."""
        self.command("M17")


class StateLogger:
    """Polls the robot's state at a fixed rate on a thread, handing each sample on.

    Parameters
    ----------
    robot : UArm
    write : callable(StateSample)
        Called with every sample, on the logger's thread (for example, a row of
        robot_state.csv for each recording).
    rate_hz : float
        Polls per second (5 Hz or more: the log is interpolated linearly to the frames' times).

    Attributes
    ----------
    latest : StateSample or None
    error : RobotError or None
        Why the log stopped, if the robot did.
    round_trips : list of float, seconds
    """

    def __init__(self, robot, write, *, rate_hz=10.0):
        self.robot, self.write, self.period = robot, write, 1.0 / float(rate_hz)
        self.latest, self.error, self.round_trips = None, None, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="robot-state", daemon=True)
        self._fresh = threading.Condition()

    def start(self):
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    @property
    def running(self):
        return self._thread.is_alive()

    def _run(self):
        next_time = time.monotonic()
        while not self._stop.is_set():
            try:
                sample = self.robot.state()
            except RobotError as exc:
                self.error = exc
                with self._fresh:
                    self._fresh.notify_all()
                return
            self.round_trips.append(sample.round_trip)
            self.write(sample)
            with self._fresh:
                self.latest = sample
                self._fresh.notify_all()
            next_time += self.period
            self._stop.wait(max(0.0, next_time - time.monotonic()))

    def wait_for(self, done, timeout):
        """Wait until ``done(sample)`` holds for a fresh sample; False after ``timeout`` seconds.

        Raises
        ------
        RobotError
            If the robot stopped answering meanwhile.
        """
        deadline = time.monotonic() + timeout
        with self._fresh:
            while True:
                if self.error is not None:
                    raise self.error
                if self.latest is not None and done(self.latest):
                    return True
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return False
                self._fresh.wait(min(left, 0.5))
