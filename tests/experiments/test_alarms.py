"""``bench alarms``' faults and measures, on runs whose estimates are the truth plus a known error:
each fault changes the log or the images as it says, and its delay is the time to the alarm."""

import numpy as np
import pytest

from o3dtrack.estimators.errormap import ErrorScale
from o3dtrack.experiments.alarms import NATS, Measured, Tracked, choose_nats, measure
from o3dtrack.experiments.faults import (
    FAULT_KINDS,
    FAULTS_PER_RUN,
    MOVING_DEG_S,
    Fault,
    faulty_log,
    plan_faults,
)
from o3dtrack.io.result import TrackResult
from o3dtrack.tracking.monitor import SequentialTest

FPS = 6.0


def _log(seconds=120.0):
    """A 5 Hz log of moves with rests: each joint in turn, 20 deg/s for 1.5 s then 1.5 s still."""
    t = np.arange(0, seconds, 0.2)
    phase = t % 3.0
    moving = phase < 1.5
    angles = np.tile([90.0, 60.0, 30.0], (len(t), 1))
    for k in range(len(t)):
        step = int(t[k] // 3.0)
        joint, sign = step % 3, (1 if (step // 3) % 2 == 0 else -1)
        angles[k:, joint] += sign * 20.0 * 0.2 * moving[k]
    return t, angles


def _tracked(arm, seconds=120.0, noise_deg=0.2, seed=0):
    """The run's estimates: the log interpolated to the frame times plus Laplace noise; a
    stopped arm's window: the estimates hold the pose of the moment it stopped."""
    rng = np.random.default_rng(seed)
    log = _log(seconds)
    stamps = np.arange(0.1, seconds - 0.2, 1 / FPS)
    truth = np.stack([np.interp(stamps, log[0], log[1][:, j]) for j in range(3)], axis=1)

    def results(angles):
        noisy = angles + rng.laplace(0, noise_deg, angles.shape)
        return [TrackResult.from_angles(np.radians(a), arm, 0.003) for a in noisy]

    faults = plan_faults(stamps, log, seed)
    tracked = Tracked(stamps, log, results(truth), faults)
    for k, fault in enumerate(faults):
        if fault.kind == "stopped arm":
            window = (stamps >= fault.start - 3.0) & (stamps < fault.start + 8.0)
            held = truth[window].copy()
            i0 = np.searchsorted(stamps[window], fault.start)
            held[i0:] = held[i0]
            tracked.stopped[k] = (stamps[window], results(held))
    return tracked, truth


@pytest.fixture(scope="module")
def scale(arm):
    rng = np.random.default_rng(7)
    poses = np.radians(rng.uniform([40, 30, 10], [140, 100, 60], (3000, 3)))
    return ErrorScale.fit(poses, np.radians(rng.laplace(0, 0.2, poses.shape)),
                          ranges=arm.limits[:, 1] - arm.limits[:, 0])


def test_each_fault_reads_in_the_log_as_it_says():
    log = _log()
    t = np.array([9.9, 10.0, 10.5, 12.0])
    at = lambda lg: np.stack([np.interp(t, lg[0], lg[1][:, j]) for j in range(3)], axis=1)  # noqa: E731
    clean = at(log)
    step = at(faulty_log(log, Fault("step", 3.0, 10.0, joint=1, sign=-1.0)))
    np.testing.assert_allclose(step - clean, [[0, 0, 0], [0, -3, 0], [0, -3, 0], [0, -3, 0]],
                               atol=1e-3)
    drift = at(faulty_log(log, Fault("drift", 1.0, 10.0, joint=2)))
    np.testing.assert_allclose((drift - clean)[:, 2], [0, 0, 0.5, 2.0], atol=1e-3)
    frozen = at(faulty_log(log, Fault("frozen log", None, 10.0)))
    np.testing.assert_allclose(frozen[1:], np.tile(clean[1], (3, 1)), atol=1e-3)
    np.testing.assert_allclose(frozen[0], clean[0], atol=1e-3)
    stopped = at(faulty_log(log, Fault("stopped arm", None, 10.0)))
    np.testing.assert_allclose(stopped, clean, atol=1e-3)


def test_faults_are_planned_in_the_run_a_frozen_log_and_a_stopped_arm_while_it_moves():
    log = _log()
    stamps = np.arange(0.1, 119.8, 1 / FPS)
    faults = plan_faults(stamps, log, seed=3)
    assert len(faults) == len(FAULT_KINDS) * FAULTS_PER_RUN
    assert all(stamps[0] + 3.0 <= f.start <= stamps[-1] - 8.0 for f in faults)
    for fault in faults:
        if fault.kind in ("frozen log", "stopped arm"):
            speed = np.abs(np.gradient(np.stack([np.interp([fault.start - 0.05, fault.start + 0.05],
                                                           log[0], log[1][:, j])
                                                 for j in range(3)]), 0.1, axis=1)).max()
            assert speed >= 0.5 * MOVING_DEG_S
    assert plan_faults(stamps, log, seed=3)[0].start == faults[0].start


def test_a_clean_run_raises_no_alarm_and_every_fault_is_caught_in_its_time(arm, scale):
    runs = [_tracked(arm, seed=s)[0] for s in range(3)]
    measured = measure(arm, runs, SequentialTest(scale))
    assert measured.false_alarms == 0
    assert measured.hours == pytest.approx(3 * 119.6 / 3600, rel=0.01)
    for label, within in (("step 3 deg", 0.5), ("step 6 deg", 0.34), ("frozen log", 1.0),
                          ("stopped arm", 1.0), ("drift 1 deg/s", 4.0)):
        cases, caught, median, worst = measured.summary(label)
        assert cases == 3 * FAULTS_PER_RUN and caught == cases, label
        assert 0 < median <= worst <= within, (label, measured.delays[label])
    # a drift shows once it is about the smallest slip looked for, not before
    assert measured.summary("drift 1 deg/s")[2] > 1.0
    # a 2-degree step at the easy poses here too
    assert measured.summary("step 2 deg")[1] == 3 * FAULTS_PER_RUN


def test_the_sensitivity_is_chosen_one_step_above_the_lowest_without_a_false_alarm():
    def curve(alarms_at):
        return {n: Measured(1.0, alarms_at(n), {}) for n in NATS}

    curves = {"one camera": curve(lambda n: 3 if n < 16 else 0),
              "two fused": curve(lambda n: 1 if n < 12 else 0)}
    assert choose_nats(curves) == NATS[NATS.index(16.0) + 1]


def test_bench_alarms_refuses_a_pair_it_cannot_read_in_one_line(tmp_path):
    from conftest import run_cli

    code, _, stderr = run_cli("bench", "alarms", "-o", tmp_path / "out", "--pair", "detailed:0:round:2",
                              check=False)
    assert code == 2 and "VARIANT:SEED:RIG:SEED" in stderr and "Traceback" not in stderr
    assert not (tmp_path / "out").exists()
