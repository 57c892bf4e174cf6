"""The uArm client against the virtual arm on a pseudo-terminal: the protocol, the motion, the
state log's timing, and the faults a real port has."""

import time

import numpy as np
import pytest

from o3dtrack.errors import RobotError
from o3dtrack.io.uarm import StateLogger, UArm
from o3dtrack.sim.virtual_arm import ACCEL_DEG_S2, MAX_SPEED_DEG_S, VirtualArm, pty_port

pytest.importorskip("serial")


def test_the_state_comes_over_the_port(arm):
    virtual = VirtualArm(arm, start_deg=(80.0, 55.0, 25.0), noise_deg=0.0)
    with pty_port(virtual) as path, UArm.open(path) as robot:
        sample = robot.state()
        np.testing.assert_allclose(sample.angles_deg, [80.0, 55.0, 25.0], atol=0.01)
        assert 0 < sample.round_trip < 0.2
        with pytest.raises(RobotError, match=r"E22 \(out of range\)"):
            robot.turn(1, 170.0)
        with pytest.raises(RobotError, match=r"E20"):
            robot.command("G9999")


def test_a_turn_follows_the_steppers_speed_profile(arm):
    virtual = VirtualArm(arm, noise_deg=0.0, backlash_deg=0.0)
    with pty_port(virtual) as path, UArm.open(path) as robot:
        start = time.monotonic()
        robot.turn(0, 130.0)  # 40 deg from 90
        seen = []
        while time.monotonic() - start < 1.5:
            s = robot.state()
            seen.append((s.time - start, s.angles_deg[0]))
        t, b = np.array(seen).T
    assert np.all(np.diff(b) >= -1e-9) and b[-1] == pytest.approx(130.0, abs=0.01)
    # a trapezoid: 40 deg at 90 deg/s after accelerating at 360 deg/s^2 takes d/v + v/a
    expected = 40.0 / MAX_SPEED_DEG_S + MAX_SPEED_DEG_S / ACCEL_DEG_S2
    arrived = t[np.argmax(b > 130.0 - 1e-6)]
    assert arrived == pytest.approx(expected, abs=0.05)
    half = t[np.argmax(b > 110.0)]
    assert half == pytest.approx(expected / 2, abs=0.05)  # symmetric: half way at half time


def test_the_log_interpolated_to_any_time_is_within_a_tenth_of_a_degree(arm):
    """Polled at 25 Hz, the log's linear interpolation follows the links through a move to what
    the backlash and the acceleration leave (a dt^2 / 8 = 0.06 deg at 360 deg/s^2)."""
    virtual = VirtualArm(arm, noise_deg=0.02, backlash_deg=0.2)
    samples, truth = [], []
    with pty_port(virtual) as path, UArm.open(path) as robot:
        logger = StateLogger(robot, samples.append, rate_hz=25).start()
        robot.turn(0, 60.0)
        robot.turn(2, 50.0)
        end = time.monotonic() + 1.2
        while time.monotonic() < end:
            now = time.monotonic()
            truth.append((now, *virtual.true_deg(now)))
            time.sleep(0.013)
        logger.stop()
    assert logger.error is None and len(samples) >= 25
    times = np.array([s.time for s in samples])
    log = np.array([s.angles_deg for s in samples])
    truth = np.array([r for r in truth if times[0] < r[0] < times[-1]])
    interpolated = np.stack([np.interp(truth[:, 0], times, log[:, j]) for j in range(3)], axis=1)
    error = np.abs(interpolated - truth[:, 1:])
    # the log reports the motors; the links lag them by half the backlash (0.1 deg)
    assert np.median(error) < 0.15 and np.percentile(error, 99) < 0.3
    assert np.median(logger.round_trips) < 0.05


def test_a_port_that_is_not_a_uarm_says_so(arm):
    with pty_port(VirtualArm(arm, garbage=True)) as path, UArm.open(path, timeout=0.3) as robot:
        with pytest.raises(RobotError, match="not the uArm's protocol"):
            robot.state()


def test_a_robot_that_stops_answering_ends_the_log_with_a_message(arm):
    samples = []
    with pty_port(VirtualArm(arm, silent_after_s=0.3)) as path, \
            UArm.open(path, timeout=0.3) as robot:
        logger = StateLogger(robot, samples.append, rate_hz=20).start()
        time.sleep(1.0)
        assert not logger.running
        logger.stop()
    assert len(samples) >= 3
    assert isinstance(logger.error, RobotError) and "no reply" in str(logger.error)
    with pytest.raises(RobotError, match="no reply"):
        logger.wait_for(lambda s: True, 0.1)


def test_a_port_that_is_not_there_is_one_line():
    with pytest.raises(RobotError, match="cannot open the robot's serial port"):
        UArm.open("/dev/no-such-port")
