"""A uArm that lives in memory and answers the serial commands o3dtrack sends a real one
(``o3dtrack.io.uarm``), on a pseudo-terminal.

Each joint moves on a trapezoidal speed profile (accelerate, cruise, brake) to the target of the
last command, as the stepper drivers do. What the arm reports is what its motors were told, not
where the links are: each link lags its motor by half the gearing's backlash, against the direction
it last turned, and the report carries a little noise. ``true_deg`` is where the links are, for the
simulated cameras. Faults for the tests: stop answering after a while, or answer garbage.
"""

from __future__ import annotations

import os
import re
import threading
import time
from contextlib import contextmanager

import numpy as np

from o3dtrack.errors import JointLimitError

#: Joint speed and acceleration limits of the simulated steppers (deg/s, deg/s^2).
MAX_SPEED_DEG_S = 90.0
ACCEL_DEG_S2 = 360.0


class _Move:
    """One joint's trapezoidal move from ``start`` to ``end`` degrees, starting at ``t0``."""

    def __init__(self, start, end, t0, speed, accel):
        self.start, self.end, self.t0 = float(start), float(end), float(t0)
        distance = abs(self.end - self.start)
        self.sign = 1.0 if self.end >= self.start else -1.0
        ramp = speed / accel  # time to reach cruising speed
        if accel * ramp * ramp >= distance:  # a triangle: never reaches it
            ramp = np.sqrt(distance / accel)
            speed = accel * ramp
        self.ramp, self.speed, self.accel = ramp, speed, accel
        self.cruise = (distance - accel * ramp * ramp) / speed if speed > 0 else 0.0
        self.duration = 2 * ramp + self.cruise

    def at(self, t):
        s = min(max(t - self.t0, 0.0), self.duration)
        a, r, c = self.accel, self.ramp, self.cruise
        if s < r:
            done = 0.5 * a * s * s
        elif s < r + c:
            done = 0.5 * a * r * r + self.speed * (s - r)
        else:
            left = self.duration - s
            done = abs(self.end - self.start) - 0.5 * a * left * left
        return self.start + self.sign * done


class VirtualArm:
    """The simulated uArm.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
        Its limits bound every command (E22 beyond them).
    start_deg : (3,)
        Where the joints start.
    speed_deg_s, accel_deg_s2 : float
        Each joint's speed and acceleration limits.
    backlash_deg, noise_deg : float
        The gearing's backlash (the links lag the motors by half of it) and the reports' noise.
    silent_after_s : float or None
        Stop answering this long after the first command (a fault for the tests).
    garbage : bool
        Answer every command with noise instead (a wrong device on the port).
    seed : int
    clock : callable
    """

    def __init__(self, arm, *, start_deg=(90.0, 60.0, 30.0), speed_deg_s=MAX_SPEED_DEG_S,
                 accel_deg_s2=ACCEL_DEG_S2, backlash_deg=0.2, noise_deg=0.02, silent_after_s=None,
                 garbage=False, seed=0, clock=time.monotonic):
        self.arm, self.clock = arm, clock
        self.speed, self.accel = float(speed_deg_s), float(accel_deg_s2)
        self.backlash, self.noise = float(backlash_deg), float(noise_deg)
        self.silent_after, self.garbage = silent_after_s, garbage
        self._rng = np.random.default_rng(seed)
        now = clock()
        start = np.asarray(start_deg, float)
        self._moves = [_Move(a, a, now, self.speed, self.accel) for a in start]
        self._direction = np.ones(3)  # the way each motor last turned
        self.attached = True
        self._first = None
        self._lock = threading.Lock()
        self._stalled, self._slips = None, []  # faults: see fault()

    # ------------------------------------------------------------------ state
    def motor_deg(self, t=None):
        """Where the motors are (what the arm reports, less noise), degrees (3,)."""
        t = self.clock() if t is None else t
        with self._lock:
            return np.array([m.at(t) for m in self._moves])

    def true_deg(self, t=None):
        """Where the links are, degrees (3,): the motors' angle less half the backlash, against
        the way each last turned, and less what the faults put in (:meth:`fault`)."""
        t = self.clock() if t is None else t
        with self._lock:
            stalled, slips = self._stalled, list(self._slips)
        if stalled is not None and t >= stalled[0]:
            return stalled[1].copy()
        links = self.motor_deg(t) - 0.5 * self.backlash * self._direction
        for since, offset in slips:
            if t >= since:
                links = links + offset
        return links

    def fault(self, kind, *, joint=None, deg=0.0):
        """From now on the links part from the motors, which report on as they are told:
        'collision', the links stop where they are; 'slip', ``joint``'s link falls ``deg``
        behind its motor (steps lost)."""
        now = self.clock()
        if kind == "collision":
            here = self.true_deg(now)
            with self._lock:
                self._stalled = (now, here)
        elif kind == "slip":
            offset = np.zeros(3)
            offset[joint] = -float(deg)
            with self._lock:
                self._slips.append((now, offset))
        else:
            raise ValueError(f"unknown fault {kind!r} (collision, slip)")

    def move_to(self, target_deg, duration=None):
        """Start every joint toward ``target_deg``, all arriving together no sooner than
        ``duration``: the arm's own program moving it, where a command would come by the port."""
        self._go(np.asarray(target_deg, float), duration)

    def moving_until(self):
        """When the last joint's move ends, on the arm's clock."""
        with self._lock:
            return max(m.t0 + m.duration for m in self._moves)

    def _go(self, target_deg, duration=None):
        """Start the joints given in ``target_deg`` (NaN: carries on as it was) toward it; with
        ``duration``, they all arrive together no sooner than that."""
        now = self.clock()
        with self._lock:
            given = ~np.isnan(target_deg)
            final = np.where(given, target_deg, [m.end for m in self._moves])
            self.arm.check_angles(np.radians(final))
            current = np.array([m.at(now) for m in self._moves])
            moves = {j: _Move(current[j], final[j], now, self.speed, self.accel)
                     for j in np.flatnonzero(given)}
            slowest = max([m.duration for m in moves.values()] + [duration or 0.0])
            for j, m in moves.items():
                c, g, a = current[j], final[j], self.accel
                if m.duration < slowest:  # slower, to arrive with the slowest joint:
                    # duration T = d / v + v / a for cruising speed v
                    d = abs(g - c)
                    speed = (a * slowest - np.sqrt(max(a * a * slowest ** 2 - 4 * a * d, 0.0))) / 2
                    m = _Move(c, g, now, min(speed, self.speed), a)
                self._moves[j] = m
                if g != c:
                    self._direction[j] = np.sign(g - c)

    # ------------------------------------------------------------------ protocol
    def handle(self, line):
        """The reply lines to one command line (none while silent)."""
        now = self.clock()
        self._first = now if self._first is None else self._first
        if self.silent_after is not None and now - self._first > self.silent_after:
            return []
        if self.garbage:
            return ["\x13\x7fGRBL 0.9j ['$' for help]"]
        match = re.match(r"\s*#(\d+)\s+(.*)$", line)
        number, body = (match.group(1), match.group(2)) if match else (None, line.strip())
        reply = self._execute(body.split())
        return [f"${number} {reply}" if number is not None else reply]

    def _execute(self, words):
        if not words:
            return "E20"
        code, args = words[0].upper(), {w[0].upper(): w[1:] for w in words[1:] if w}
        try:
            values = {k: float(v) for k, v in args.items()}
        except ValueError:
            return "E21"
        if code == "P2200":
            reported = self.motor_deg() + self._rng.normal(0.0, self.noise, 3)
            b, l, r = reported
            return f"ok B{b:.2f} L{l:.2f} R{r:.2f}"
        if code == "M2019":
            self.attached = False
            return "ok"
        if code == "M17":
            self.attached = True
            return "ok"
        if code == "G2202":
            if "N" not in values or "V" not in values or values["N"] not in (0, 1, 2):
                return "E21"
            target = np.full(3, np.nan)
            target[int(values["N"])] = values["V"]
            return self._move(target)
        if code == "G0":
            if not all(k in values for k in "XYZ"):
                return "E21"
            try:
                target = np.degrees(self.arm.angles_from_tool(
                    np.array([values["X"], values["Y"], values["Z"]]) / 1000.0))
            except JointLimitError:
                return "E22"
            tool_now = self.arm.tool_from_angles(np.radians(self.motor_deg()))
            distance = np.linalg.norm(tool_now - np.array([values[k] for k in "XYZ"]) / 1000)
            speed = values.get("F", 6000.0) / 60.0 / 1000.0  # mm/min -> m/s
            return self._move(target, distance / max(speed, 1e-6))
        return "E20"

    def _move(self, target, duration=None):
        if not self.attached:
            return "E25"
        try:
            self._go(target, duration)
        except JointLimitError:
            return "E22"
        return "ok"

    # ------------------------------------------------------------------ serving
    def serve(self, fd, stop):
        """Answer the command lines read from file descriptor ``fd`` until ``stop`` is set."""
        import select

        buffer = b""
        while not stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(fd, 4096)
            except OSError:  # the other side closed
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                for reply in self.handle(line.decode("ascii", "replace")):
                    os.write(fd, (reply + "\n").encode("ascii", "replace"))


@contextmanager
def pty_port(virtual):
    """Serve ``virtual`` on a new pseudo-terminal; yields the path to open as its serial port."""
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    stop = threading.Event()
    thread = threading.Thread(target=virtual.serve, args=(master, stop), name="virtual-uarm",
                              daemon=True)
    thread.start()
    try:
        yield os.ttyname(slave)
    finally:
        stop.set()
        thread.join()
        os.close(master)
        os.close(slave)
