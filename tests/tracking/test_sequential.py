"""The monitor's sequential test: each frame's difference weighed against the error the model
makes at that pose on frames it was not fitted on, the evidence of a slip added up."""

import numpy as np
import pytest

from o3dtrack.estimators.errormap import ErrorScale
from o3dtrack.experiments.faults import lost_steps
from o3dtrack.io.result import TrackResult
from o3dtrack.tracking.monitor import (
    ALARM_NATS,
    Monitor,
    RobotLog,
    SequentialTest,
    Thresholds,
    alarm_rule,
)

FPS = 6.0


def _motion(t):
    return np.stack([90 + 40 * np.sin(0.21 * t), 60 + 25 * np.sin(0.17 * t + 1),
                     40 + 20 * np.cos(0.23 * t)], axis=1)


def _hard(pose_deg):
    """The fit's error scale (deg) at each pose: L is read poorly where B is above 110 deg."""
    scale = np.full(pose_deg.shape, 0.2)
    scale[:, 1] += 1.3 / (1 + np.exp(-(pose_deg[:, 0] - 110) / 5))
    return scale


def _fits(arm, seconds, seed):
    """Fits of a run: the truth plus Laplace errors of the pose's scale (``_hard``), and
    residuals that tell nothing; the robot's 25 Hz log, frame times and the results."""
    rng = np.random.default_rng(seed)
    log_t = np.arange(0, seconds, 1 / 25)
    stamps = np.arange(0.1, seconds - 0.1, 1 / FPS)
    truth = _motion(stamps)
    errors = rng.laplace(0, _hard(truth))
    residuals = 0.003 * np.exp(0.1 * rng.standard_normal(len(stamps)))
    results = [TrackResult.from_angles(np.radians(a), arm, float(r))
               for a, r in zip(truth + errors, residuals)]
    return RobotLog(log_t, _motion(log_t)), stamps, results, truth, errors, residuals


@pytest.fixture(scope="module")
def scale(arm):
    """Learned on a run of its own: the runs below are held out of it."""
    _, _, _, truth, errors, residuals = _fits(arm, 1200.0, seed=99)
    return ErrorScale.fit(np.radians(truth), np.radians(errors), residuals,
                          ranges=arm.limits[:, 1] - arm.limits[:, 0])


def _watch(arm, robot, stamps, results, rule):
    monitor = Monitor(arm, robot, rule)
    checks = [monitor.check(k, t, r) for k, (t, r) in enumerate(zip(stamps, results))]
    return [e for e in monitor.events if e["event"] == "diverged"], checks


def test_the_error_scale_learns_how_the_error_grows_with_the_pose_and_the_residual(arm, rng):
    n = 4000
    poses = np.radians(np.column_stack([rng.uniform(20, 160, n), rng.uniform(20, 120, n),
                                        rng.uniform(0, 80, n)]))
    residuals = 0.003 * np.exp(rng.uniform(-0.5, 1.0, n))
    ratio = np.maximum(residuals / np.median(residuals), 1.0)
    truth_scale = np.radians(_hard(np.degrees(poses))) * ratio[:, None]
    errors = rng.laplace(0, truth_scale)
    errors[::200] = np.radians(rng.uniform(-60, 60, (len(errors[::200]), 3)))  # lost fits
    fitted = ErrorScale.fit(poses, errors, residuals, ranges=arm.limits[:, 1] - arm.limits[:, 0])
    assert fitted.power == pytest.approx(1.0, abs=0.5)
    assert 1e-3 <= fitted.outlier_share <= 3e-2
    easy, hard = np.radians([60.0, 70.0, 40.0]), np.radians([140.0, 70.0, 40.0])
    typical = fitted.typical_residual
    assert np.degrees(fitted.scale(easy, typical)[1]) == pytest.approx(0.2, rel=0.35)
    assert np.degrees(fitted.scale(hard, typical)[1]) == pytest.approx(1.5, rel=0.35)
    assert fitted.scale(easy, 2 * typical)[1] > 1.5 * fitted.scale(easy, typical)[1]
    # one file holds it
    fitted.save(tmp := __import__("pathlib").Path(__import__("tempfile").mkdtemp()) / "s.npz")
    again = ErrorScale.load(tmp)
    np.testing.assert_allclose(again.scale(hard, typical), fitted.scale(hard, typical))


def test_a_clean_run_with_hard_poses_raises_nothing_where_fixed_thresholds_alarm(arm, scale):
    robot, stamps, results, truth, _, _ = _fits(arm, 600.0, seed=1)
    alarms, checks = _watch(arm, robot, stamps, results, SequentialTest(scale))
    assert alarms == []
    # thresholds low enough to catch a 3-degree slip at the easy poses alarm at the hard ones
    alarms, _ = _watch(arm, robot, stamps, results, Thresholds(deg=2.0, mm=np.inf))
    assert alarms and all(truth[np.searchsorted(stamps, a["timestamp_s"]), 0] > 100
                          for a in alarms)
    assert max(c.evidence for c in checks if c.evidence is not None) < ALARM_NATS


@pytest.mark.parametrize("size,within", [(3.0, 0.5), (6.0, 2 / FPS)])
def test_a_step_is_alarmed_in_time_and_in_its_joint(arm, scale, size, within):
    robot, stamps, results, truth, _, _ = _fits(arm, 200.0, seed=2)
    easy = np.flatnonzero(truth[:, 0] < 90)
    for k, start in enumerate(stamps[easy[::97]][1:6] + 0.05):
        joint = k % 3
        alarms, _ = _watch(arm, lost_steps(robot, joint, size, start), stamps, results,
                           SequentialTest(scale))
        assert len(alarms) >= 1 and alarms[0]["joint"] == joint, (start, alarms)
        assert start <= alarms[0]["timestamp_s"] <= start + within + 1e-6


def test_one_lost_fit_is_no_alarm_and_two_frames_are_the_least(arm, scale):
    robot, stamps, results, _, _, _ = _fits(arm, 60.0, seed=3)
    spiked = list(results)
    spiked[100] = TrackResult.from_angles(spiked[100].angles + np.radians([0, 30, 0]), arm,
                                          spiked[100].residual)
    alarms, checks = _watch(arm, robot, stamps, spiked, SequentialTest(scale))
    assert alarms == [] and ALARM_NATS / 2 <= checks[100].evidence < ALARM_NATS
    spiked[101] = TrackResult.from_angles(spiked[101].angles + np.radians([0, 30, 0]), arm,
                                          spiked[101].residual)
    alarms, _ = _watch(arm, robot, stamps, spiked, SequentialTest(scale))
    assert [a["timestamp_s"] for a in alarms] == [pytest.approx(stamps[101], abs=1e-6)]


def test_lost_fits_of_either_sign_are_no_slip_that_grows(arm, scale):
    """Two fits lost the opposite ways, with or without a good one between, fit a straight line
    exactly, but a slip that grows starts near nothing: no alarm."""
    robot, stamps, results, _, _, _ = _fits(arm, 60.0, seed=4)
    for pattern in ([8.0, -8.0], [8.0, 0.0, -8.0], [-8.0, 0.0, 8.0]):
        lost = list(results)
        for k, offset in enumerate(pattern):
            if offset:
                lost[200 + k] = TrackResult.from_angles(
                    lost[200 + k].angles + np.radians([0, offset, 0]), arm, lost[200 + k].residual)
        alarms, checks = _watch(arm, robot, stamps, lost, SequentialTest(scale))
        assert alarms == [], pattern
        assert max(c.evidence for c in checks[200:210]) < ALARM_NATS


def test_fits_without_a_residual_learn_a_scale_by_pose_alone(arm):
    rng = np.random.default_rng(5)
    poses = np.radians(rng.uniform([40, 30, 10], [140, 100, 60], (600, 3)))
    errors = np.radians(rng.laplace(0, 0.4, poses.shape))
    fitted = ErrorScale.fit(poses, errors, np.full(len(poses), np.nan),
                            ranges=arm.limits[:, 1] - arm.limits[:, 0])
    assert fitted is not None and fitted.typical_residual is None and fitted.power == 0.0
    assert np.degrees(fitted.scale(poses[0], None)) == pytest.approx([0.4] * 3, rel=0.3)
    assert ErrorScale.fit(poses[:5], errors[:5], ranges=arm.limits[:, 1] - arm.limits[:, 0]) is None


def test_the_rule_is_the_sequential_test_where_the_model_learned_its_held_out_errors(arm, scale):
    class Graph:
        kind = "graph"
        metrics_ = {"train_mae_deg_corrected": [0.2, 0.4, 0.6]}
        error_scale_ = scale

    rule = alarm_rule(Graph(), arm)
    assert isinstance(rule, SequentialTest) and rule.nats == ALARM_NATS
    assert "nats" in rule.describe() and "held-out" in rule.describe()
    assert alarm_rule(Graph(), arm, nats=20.0).nats == 20.0
    assert isinstance(alarm_rule(Graph(), arm, deg=3.0, mm=20.0), Thresholds)
    assert isinstance(alarm_rule(Graph(), arm, measure="error"), Thresholds)
    from o3dtrack.errors import MonitorError

    with pytest.raises(MonitorError, match="two rules"):
        alarm_rule(Graph(), arm, nats=20.0, deg=3.0)
    Graph.error_scale_ = None  # a model trained before: thresholds, or a one-line refusal
    assert isinstance(alarm_rule(Graph(), arm), Thresholds)
    with pytest.raises(MonitorError, match="train monitor"):
        alarm_rule(Graph(), arm, measure="sequential")
