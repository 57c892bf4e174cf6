"""The safety monitor: the estimate against the robot's reported state, its alarms and events."""

import csv
import json

import numpy as np
import pytest

from o3dtrack.arm.loader import load_arm
from o3dtrack.errors import MonitorError
from o3dtrack.experiments.faults import held_divergence, lost_steps
from o3dtrack.io.output import read_track
from o3dtrack.io.recording import Recording
from o3dtrack.io.result import TrackResult
from o3dtrack.tracking.monitor import (
    FACTOR,
    TAIL_FACTOR,
    Monitor,
    RobotLog,
    Thresholds,
    divergence_tail,
)

from conftest import run_cli

FPS = 30.0


def _run(arm, seconds=20.0, noise_deg=0.3, seed=0):
    """A smooth motion logged at 25 Hz, and a tracker's estimates of it at 30 FPS: the truth
    plus Gaussian noise, with a fit residual of about 3 mm."""
    rng = np.random.default_rng(seed)
    log_t = np.arange(0, seconds, 1 / 25)
    log = np.stack([90 + 30 * np.sin(0.4 * log_t), 60 + 15 * np.sin(0.3 * log_t),
                    30 + 10 * np.cos(0.5 * log_t)], axis=1)
    stamps = np.arange(0.1, seconds - 0.1, 1 / FPS)
    truth = np.stack([np.interp(stamps, log_t, log[:, j]) for j in range(3)], axis=1)
    estimates = truth + rng.normal(0, noise_deg, truth.shape)
    results = [TrackResult.from_angles(np.radians(a), arm, 0.003 + 0.0003 * rng.standard_normal())
               for a in estimates]
    return RobotLog(log_t, log), stamps, results


def _watch(arm, robot, stamps, results, **kwargs):
    monitor = Monitor(arm, robot, Thresholds(deg=2.0, mm=10.0, **kwargs))
    return monitor, [monitor.check(k, t, r) for k, (t, r) in enumerate(zip(stamps, results))]


def test_a_normal_run_raises_nothing_and_its_divergence_is_the_estimates_error(arm):
    robot, stamps, results = _run(arm)
    monitor, checks = _watch(arm, robot, stamps, results)
    assert monitor.events == [] and all(c.status is None for c in checks)
    for t, r, c in zip(stamps[::50], results[::50], checks[::50]):
        truth, _ = robot.at(t)
        np.testing.assert_allclose(c.values[:3], truth)
        assert c.values[3] == pytest.approx(np.abs(np.degrees(r.angles) - truth).max())
        tool = 1000 * arm.tool_from_angles(np.radians(truth))
        assert c.values[4] == pytest.approx(np.linalg.norm(1000 * r.tool - tool))


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_lost_steps_of_three_degrees_are_alarmed_within_half_a_second(arm, joint):
    robot, stamps, results = _run(arm, seed=joint)
    start = 8.0
    monitor, checks = _watch(arm, lost_steps(robot, joint, 3.0, start), stamps, results)
    alarms = [e for e in monitor.events if e["event"] == "diverged"]
    assert len(alarms) == 1 and alarms[0]["joint"] == joint
    assert start <= alarms[0]["timestamp_s"] <= start + 0.5
    # the rows from the alarm on say so, with the estimate kept
    after = [c for t, c in zip(stamps, checks) if t >= alarms[0]["timestamp_s"]]
    assert all(c.status == "diverged" and c.values[3] > 2.0 for c in after[:-1])


def _stop_and_go(seconds=30.0, accel=360.0, speed=90.0, move=40.0, dwell=1.0):
    """A uArm-like program: each joint in turn moves ``move`` degrees (half that in L and R)
    with ramps of ``accel`` deg/s^2 up to ``speed``, then holds for ``dwell`` s; the times
    (ms apart) and angles (n, 3), degrees."""
    ramp = speed / accel
    total = 2 * ramp + (move - speed * ramp) / speed
    t = np.arange(0, total, 1e-3)
    speeds = np.clip(np.minimum.reduce([accel * t, np.full_like(t, speed), accel * (total - t)]),
                     0, None)
    steps, sign = [], 1.0
    for k in range(int(seconds / (total + dwell)) + 1):
        joint = k % 3
        step = np.zeros((len(t) + int(1000 * dwell), 3))
        step[:len(t), joint] = sign * (1.0 if joint == 0 else 0.5) * speeds * 1e-3
        steps.append(step)
        sign = -sign if joint == 2 else sign
    angles = np.array([90.0, 60.0, 30.0]) + np.cumsum(np.concatenate(steps), axis=0)
    return np.arange(len(angles)) * 1e-3, angles


def test_the_filters_lag_where_the_arm_starts_and_stops_is_not_a_divergence(arm, rng):
    """A filter fitted on smooth motion lags an arm that starts and stops with a motor's
    ramps by degrees. The robot's state is put through the same filter steps: its lag is not
    taken for a fault, and a 3-degree slip in the middle of such moves is still alarmed in
    0.5 s."""
    from dataclasses import replace

    from o3dtrack.estimators.smoothing import KalmanSmoother
    from o3dtrack.tracking.loop import filtered

    fps = 6.0
    t = np.arange(0, 150, 1 / fps)
    smooth = np.stack([90 + 30 * np.sin(0.4 * t), 60 + 15 * np.sin(0.3 * t),
                       30 + 10 * np.cos(0.5 * t)], axis=1)
    smoother = KalmanSmoother(dt=1 / fps).fit(np.radians(smooth + rng.normal(0, 0.3, smooth.shape)))
    times, angles = _stop_and_go()
    log_t = np.arange(0, times[-1], 1 / 25)
    robot = RobotLog(log_t, np.stack([np.interp(log_t, times, a) for a in angles.T], axis=1))
    stamps = np.arange(0.1, times[-1] - 0.1, 1 / fps)
    truth = np.stack([np.interp(stamps, times, a) for a in angles.T], axis=1)
    online = smoother.online()
    results = [filtered(TrackResult.from_angles(np.radians(a), arm, 0.003), online, arm, s)
               for a, s in zip(truth + rng.normal(0, 0.3, truth.shape), stamps)]
    monitor, checks = _watch(arm, robot, stamps, results)
    assert monitor.events == [] and max(c.values[3] for c in checks) < 1.0
    # judged against the reported state as it is, the filter's lag would be a fault
    unfiltered = [replace(r, filter_step=None, observed=None) for r in results]
    _, checks = _watch(arm, robot, stamps, unfiltered)
    assert held_divergence(checks, stamps, 0.15, 3) > 3.0
    for start in np.arange(3.0, 27.0, 1.7):  # at every phase of the moves
        joint = int(start) % 3
        monitor, _ = _watch(arm, lost_steps(robot, joint, 3.0, start), stamps, results)
        alarms = [e for e in monitor.events if e["event"] == "diverged"]
        assert len(alarms) == 1 and alarms[0]["joint"] == joint
        assert start <= alarms[0]["timestamp_s"] <= start + 0.5


def test_a_short_spike_is_not_an_alarm_and_a_fault_that_ends_is_recovered(arm):
    robot, stamps, results = _run(arm)
    spiked = list(results)
    spiked[100] = TrackResult.from_angles(spiked[100].angles + np.radians([0, 8, 0]), arm, 0.003)
    monitor, _ = _watch(arm, robot, stamps, spiked)
    assert monitor.events == []
    # a 5-degree slip for 2 s, then the log agrees again
    shifted = lost_steps(robot, 1, 5.0, 5.0)
    shifted.angles[robot.times >= 7.0, 1] += 5.0
    monitor, _ = _watch(arm, shifted, stamps, results)
    assert [e["event"] for e in monitor.events] == ["diverged", "recovered"]
    assert 7.0 <= monitor.events[1]["timestamp_s"] <= 7.2


def test_the_divergence_held_for_the_confirm_window_is_the_threshold_of_no_alarm(arm):
    robot, stamps, results = _run(arm)
    # a 3-degree bump for 0.4 s: above the noise, shorter than a fault
    bumped = [TrackResult.from_angles(r.angles + np.radians([0, 0, 3.0]), arm, 0.003)
              if 9.0 <= t < 9.4 else r for t, r in zip(stamps, results)]
    _, checks = _watch(arm, robot, stamps, bumped)
    held = held_divergence(checks, stamps, 0.15, 3)
    # about the bump less the noise, never the single-frame peak
    assert 2.0 < held < max(c.values[3] for c in checks)
    for deg, alarms in ((held + 1e-6, 0), (held - 1e-3, 1)):
        monitor = Monitor(arm, robot, Thresholds(deg=deg, mm=np.inf))
        for k, (t, r) in enumerate(zip(stamps, bumped)):
            monitor.check(k, t, r)
        assert sum(e["event"] == "diverged" for e in monitor.events) == alarms


def test_misses_go_blind_only_when_they_last_and_a_silent_robot_is_its_own_event(arm):
    robot, stamps, results = _run(arm)
    missing = [TrackResult("no_arm") if 5.0 <= t < 5.5 or 10.0 <= t < 12.0 else r
               for t, r in zip(stamps, results)]
    monitor, checks = _watch(arm, robot, stamps, missing, blind_s=1.0)
    assert [e["event"] for e in monitor.events] == ["blind", "seen"]
    assert monitor.events[0]["timestamp_s"] == pytest.approx(11.0, abs=2.5 / FPS)
    assert not any(c.status == "diverged" for c in checks)
    # a 2 s gap in the robot's log
    keep = (robot.times < 14.0) | (robot.times > 16.0)
    gappy = RobotLog(robot.times[keep], robot.angles[keep])
    monitor, checks = _watch(arm, gappy, stamps, results)
    silent = [t for t, c in zip(stamps, checks) if c.status == "robot_silent"]
    assert [e["event"] for e in monitor.events] == ["robot_silent", "robot_back"]
    last = gappy.times[gappy.times < 14.0].max()
    back = gappy.times[gappy.times > 16.0].min()
    assert last + gappy.silent_s <= min(silent) and max(silent) < back
    assert len(silent) >= (2.0 - gappy.silent_s) * FPS - 2


def test_an_estimate_that_does_not_explain_its_cloud_is_occluded_not_diverged(arm):
    robot, stamps, results = _run(arm)
    # a hand over the arm: the fit is pulled 10 degrees off and its residual is five times
    hand = [TrackResult.from_angles(r.angles + np.radians([10, 0, 0]), arm, 0.015)
            if 6.0 <= t < 6.6 else r for t, r in zip(stamps, results)]
    monitor = Monitor(arm, robot, Thresholds(deg=2.0, mm=10.0))
    screened = [monitor.screen(r) for r in hand]
    checks = [monitor.check(k, t, r) for k, (t, r) in enumerate(zip(stamps, screened))]
    assert [e["event"] for e in monitor.events] == ["occluded"]
    assert {r.status for t, r in zip(stamps, screened) if 6.0 <= t < 6.6} == {"occluded"}
    assert {r.status for t, r in zip(stamps, screened) if not 6.0 <= t < 6.6} == {"ok"}
    assert not any(c.status for c in checks)  # a miss, not an alarm


def test_the_divergence_tail_is_a_percentile_of_the_estimates_error_in_angle_and_at_the_tool(arm):
    n = 1000
    t = np.arange(n) / FPS
    truth = np.radians(np.stack([90 + 30 * np.sin(0.4 * t), 60 + 15 * np.sin(0.3 * t),
                                 30 + 10 * np.cos(0.5 * t)], axis=1))
    # the base turned by an error growing from 0 to 2 degrees over the run: the tool moves on a
    # circle about the base axis (z), a chord of 2 r sin(error / 2) at its distance r from it
    error = np.linspace(0.0, 2.0, n)
    predicted = truth.copy()
    predicted[:, 0] += np.radians(error)
    predicted[::10] = np.nan  # misses count for neither
    tail = divergence_tail(arm, predicted, truth, t)
    kept = np.isfinite(predicted).all(axis=1)
    assert tail["frames"] == kept.sum()
    assert tail["deg"] == pytest.approx(np.percentile(error[kept], 99), abs=1e-3)
    r = np.hypot(*arm.tool_from_angles(truth)[:, :2].T)
    chord_mm = 1000 * 2 * r * np.sin(np.radians(error) / 2)
    assert tail["mm"] == pytest.approx(np.percentile(chord_mm[kept], 99), rel=1e-3)
    assert divergence_tail(arm, predicted[:100], truth[:100], t[:100]) is None  # too few to tell


def test_thresholds_come_from_the_models_measured_error(arm):
    class Tailed:
        kind = "graph"
        metrics_ = {"train_mae_deg_corrected": [0.2, 0.4, 0.6],
                    "train_divergence_tail": {"percentile": 99.0, "deg": 0.8, "mm": 3.0}}

    derived = Thresholds.for_model(Tailed(), arm, measure="tail")
    assert (derived.deg, derived.mm) == pytest.approx((TAIL_FACTOR * 0.8, TAIL_FACTOR * 3.0))
    assert "percentile" in derived.describe()
    assert Thresholds.for_model(Tailed(), arm, measure="tail", factor=2.0).mm == pytest.approx(6.0)
    by_error = Thresholds.for_model(Tailed(), arm)  # the mean error, the tail told beside it
    assert by_error.deg == pytest.approx(FACTOR * 0.4)
    assert "0.80 deg / 3.0 mm" in by_error.describe()

    class Network:  # a CNN: the tail of the estimate the monitor judges, where it has one
        kind = "cnn"
        training_ = {"best_val_mae_deg": [0.2, 0.4, 0.6],
                     "train_divergence_tail": {"percentile": 99.0, "deg": 0.5, "mm": 2.0}}

    by_default = Thresholds.for_model(Network(), arm)
    assert (by_default.deg, by_default.mm) == pytest.approx((TAIL_FACTOR * 0.5, TAIL_FACTOR * 2.0))
    assert Thresholds.for_model(Network(), arm, measure="error").deg == pytest.approx(FACTOR * 0.4)

    class Model:
        kind = "cnn"
        metrics_ = {"best_val_mae_deg": [0.2, 0.4, 0.6]}

    derived = Thresholds.for_model(Model(), arm, factor=5.0)  # no tail: the mean error
    assert derived.deg == pytest.approx(2.0)
    reach = 1000 * (arm.lower_arm + arm.forearm)
    assert derived.mm == pytest.approx(np.radians(2.0) * reach)
    assert "validation" in derived.describe()
    assert Thresholds.for_model(Model(), arm, deg=1.0).deg == 1.0
    with pytest.raises(MonitorError, match="no divergence tail"):
        Thresholds.for_model(Model(), arm, measure="tail")
    Model.metrics_ = {}
    with pytest.raises(MonitorError, match="--max-deg"):
        Thresholds.for_model(Model(), arm)


def test_track_logs_the_robot_beside_each_row_and_monitor_alarms_on_a_slip(rig_runs, left_model,
                                                                          tmp_path):
    calib, model = left_model
    test = rig_runs / "test" / "left"
    rec = Recording(test)
    out = tmp_path / "track.csv"
    run_cli("track", test, "--calib", calib, "--model", model, "-o", out, "--robot",
            test / "robot_state.csv")
    header = out.read_text().splitlines()[0].split(",")
    assert header[-3:] == ["robot_alpha0_deg", "robot_alpha1_deg", "robot_alpha2_deg"]
    rows = np.genfromtxt(out, delimiter=",", skip_header=1, usecols=(10, 11, 12))
    truth, _ = rec.state_at()
    np.testing.assert_allclose(rows, truth, atol=2e-3)

    # the robot reports R 40 degrees off from the 6th frame on: the arm slipped
    log = RobotLog.from_csv(test / "robot_state.csv")
    slipped = lost_steps(log, 2, 40.0, rec.timestamps[5] - 1.0)
    path = tmp_path / "slipped.csv"
    np.savetxt(path, np.column_stack([slipped.times, slipped.angles]), delimiter=",",
               header="timestamp_s,alpha0_deg,alpha1_deg,alpha2_deg", comments="", fmt="%.6f")
    code, stdout, stderr = run_cli(
        "monitor", test, "--calib", calib, "--model", model, "-o", tmp_path / "mon.csv",
        "--robot", path, "--smooth", "none", "--max-deg", "20", "--max-mm", "150",
        "--confirm", "0", "--json-lines", "--exit-on-alarm", check=False)
    assert code == 3, stderr
    assert "alarm above 20.00 deg or 150.0 mm" in stderr
    events = [json.loads(line) for line in stdout.splitlines() if '"event"' in line]
    assert [e["event"] for e in events] == ["diverged"] and events[0]["joint"] == 2
    assert events[0]["frame"] == 6  # two frames above (5 and 6), then the alarm and the stop
    index, _, angles, _, ok = read_track(tmp_path / "mon.csv")
    assert index.tolist() == list(range(7))
    status = [line.split(",")[8] for line in (tmp_path / "mon.csv").read_text().splitlines()[1:]]
    assert status[-1] == "diverged" and "diverged" not in status[:-1]


def test_a_robot_on_its_port_is_polled_beside_the_frames_until_it_falls_silent(arm):
    import time

    from o3dtrack.io.uarm import UArm
    from o3dtrack.sim.virtual_arm import VirtualArm, pty_port
    from o3dtrack.tracking.monitor import LiveRobot

    virtual = VirtualArm(arm, start_deg=(80.0, 55.0, 25.0), noise_deg=0.0, backlash_deg=0.0,
                         silent_after_s=1.0)
    with pty_port(virtual) as path, UArm.open(path, timeout=0.3) as robot:
        live = LiveRobot(robot, rate_hz=25.0)
        try:
            time.sleep(0.4)
            state, age = live.at(None)
            np.testing.assert_allclose(state, [80.0, 55.0, 25.0], atol=1e-3)
            assert age < 2.5 / 25.0
            time.sleep(1.5)  # the arm stops answering after 1 s
            state, age = live.at(None)
            assert state is None and age > live.silent_s
            assert "no reply" in str(live.error)
        finally:
            live.close()


def test_the_unexplained_share_is_the_part_of_a_cloud_off_the_posed_arm(arm, rng):
    from o3dtrack.estimators.graphfit import SEGMENT_EDGE, moving_segments, unexplained

    angles = np.radians([90.0, 60.0, 30.0])
    segments = moving_segments(arm, angles)
    # points on each moving link's tube, at its radius
    t = rng.uniform(0, 1, (900, 1))
    k = rng.integers(len(segments), size=900)
    axis = segments[k, 0] + t * (segments[k, 1] - segments[k, 0])
    offset = rng.normal(size=(900, 3))
    offset /= np.linalg.norm(offset, axis=1, keepdims=True)
    on_arm = axis + offset * arm.link_radii[SEGMENT_EDGE][k][:, None]
    on_arm = on_arm[~arm.in_base_zone(on_arm)]
    assert unexplained(arm, on_arm, angles) == 0.0
    # a hand 15 cm in front of the forearm, a third of the cloud
    hand = segments[1].mean(axis=0) + [0.0, -0.15, 0.0] + rng.normal(0, 0.02, (len(on_arm) // 2, 3))
    share = unexplained(arm, np.concatenate([on_arm, hand]), angles)
    assert share == pytest.approx(1 / 3, abs=0.07)
    # the same cloud against a pose 20 degrees off in B: most of it is off the arm
    assert unexplained(arm, on_arm, angles + np.radians([20.0, 0, 0])) > 0.5
    # the base zone is left out: the turret turning there is off the moving links' tubes
    radius, bottom, top = arm.base_zone()
    around = rng.uniform(0, 2 * np.pi, 300)
    turret = np.column_stack([0.8 * radius * np.cos(around), 0.8 * radius * np.sin(around),
                              rng.uniform(bottom, top, 300)])
    assert unexplained(arm, np.concatenate([on_arm, turret]), angles) == 0.0
    assert unexplained(arm, turret + [0.0, 0.0, top - bottom], angles) > 0.5


def test_a_frame_that_waited_in_the_camera_queue_is_judged_at_its_arrival(arm, rig_runs,
                                                                         tmp_path):
    """A live frame held in the camera's queue while a slow fit ran is compared with the robot's
    state when the frame arrived, not when it was taken: otherwise a moving arm would seem
    to lag its own log by the wait."""
    import time

    from o3dtrack.io.sources import PacedSource
    from o3dtrack.tracking.loop import track_source
    from o3dtrack.tracking.monitor import RobotColumns

    fps = 20

    class SlowNowAndThen:
        """A tracker whose every fifth fit takes three frame intervals."""

        def __init__(self):
            self.arm, self.taken = arm, []

        def reset(self):
            pass

        def track(self, frame):
            self.taken.append(time.monotonic())
            time.sleep((3.0 if frame.index % 5 == 2 else 0.1) / fps)
            return None, TrackResult.from_angles(np.radians([90.0, 60.0, 30.0]), arm)

    class Robot:
        """Reports when it was asked about: the time a frame is judged at."""

        def __init__(self):
            self.asked = []

        def at(self, timestamp, arrived=None):
            self.asked.append(arrived)
            return np.zeros(3), 0.0

    frames = [Recording(rig_runs / "test" / "left").frame(i) for i in range(3)]
    source = PacedSource(frames, fps, 1.5, queue=4)
    tracker, robot = SlowNowAndThen(), Robot()
    run = track_source(source, tracker, tmp_path / "o.csv", smooth="none",
                       monitor=RobotColumns(robot))
    assert run.rows == 30 and source.dropped == 0
    asked, taken = np.array(robot.asked), np.array(tracker.taken)
    # judged at the camera's pace, one interval apart, though the frames were taken in bursts
    np.testing.assert_allclose(np.diff(asked), 1 / fps, atol=0.01)
    waited = taken - asked
    assert waited.max() > 1.5 / fps and np.all(waited >= -0.005)


def test_a_graph_model_keeps_its_training_runs_divergence_tail_for_the_thresholds(arm, left_model):
    from o3dtrack.tracking.models import load_model

    calib, model = left_model
    fitted = load_model(model, arm)
    tail = fitted.metrics_["train_divergence_tail"]
    # every frame with an estimate, less the few the screening takes for occluded
    assert 0.9 * fitted.metrics_["frames"] <= tail["frames"] <= fitted.metrics_["frames"]
    # the largest joint error of nearly every frame is above each joint's mean error
    assert max(fitted.metrics_["train_mae_deg_corrected"]) < tail["deg"]
    thresholds = Thresholds.for_model(fitted, arm, measure="tail")
    assert thresholds.deg == pytest.approx(TAIL_FACTOR * tail["deg"])
    assert thresholds.mm == pytest.approx(TAIL_FACTOR * tail["mm"])


def test_monitor_takes_its_thresholds_from_the_tail_or_says_in_one_line_the_model_has_none(
        rig_runs, left_model, tmp_path):
    import shutil

    calib, model = left_model
    test = rig_runs / "test" / "left"
    args = ("monitor", test, "--calib", calib, "-o", tmp_path / "mon.csv", "--robot",
            test / "robot_state.csv", "--thresholds", "tail", "--max-frames", "2")
    code, _, stderr = run_cli(*args, "--model", model, check=False)
    tail = json.loads((model / "manifest.json").read_text())["training"]["train_divergence_tail"]
    assert code == 0, stderr
    assert f"alarm above {TAIL_FACTOR * tail['deg']:.2f} deg" in stderr
    untailed = tmp_path / "untailed"  # a model whose manifest holds no divergence tail
    shutil.copytree(model, untailed)
    manifest = json.loads((untailed / "manifest.json").read_text())
    del manifest["training"]["train_divergence_tail"]
    (untailed / "manifest.json").write_text(json.dumps(manifest))
    code, _, stderr = run_cli(*args, "--model", untailed, check=False)
    assert code == 1 and "no divergence tail" in stderr and "Traceback" not in stderr


def test_the_virtual_rig_runs_live_and_a_slip_put_into_its_arm_is_alarmed_in_time(left_model,
                                                                                   tmp_path):
    """The whole chain live: the virtual uArm holding its calibration poses on its own, polled
    over its pseudo-terminal through the serial code, the simulator's left camera drawing where
    its links are, the tracker and the monitor. Between the frames of 2 and 2.17 seconds, its L
    link falls 10 degrees behind its motor (lost steps): the monitor alarms on L within half a
    second of the first frame that shows it, and not before.
    The model is trained on a short run and errs 2-3 degrees here, so the threshold is given (its
    own, 5 times its 1.9 degree training error, would be 9.5)."""
    calib, model = left_model
    code, stdout, stderr = run_cli(
        "monitor", "sim:left", "--calib", calib, "--model", model, "-o", tmp_path / "live.csv",
        "--robot", "virtual", "--motion", "hold", "--fault", "slip:L:10@2.08", "--max-deg", "5",
        "--max-mm", "100", "--json-lines", "--exit-on-alarm", check=False)
    assert code == 3, stderr
    assert "virtual arm: slip of 10 deg in L at 2.08 s" in stderr
    events = [json.loads(line) for line in stdout.splitlines() if '"event"' in line]
    # the frame the link jumps in may be one the fit does not explain: a miss, not an alarm,
    # and the slip reaches the filter from the first frame after it that the monitor trusts
    alarms = [e for e in events if e["event"] != "occluded"]
    assert [e["event"] for e in alarms] == ["diverged"], events
    assert all(e["timestamp_s"] >= 2.0 for e in events), events
    index, stamps, angles, _, ok = read_track(tmp_path / "live.csv")
    with open(tmp_path / "live.csv", newline="") as f:
        status = np.array([row["status"] for row in csv.DictReader(f)])
    trusted = stamps[(stamps >= 2.08) & (status != "occluded")][0]
    # (the events' times are rounded to the microsecond)
    assert alarms[0]["joint"] == 1 and 2.08 <= alarms[0]["timestamp_s"] <= trusted + 0.5 + 1e-6, (
        events, trusted)
    # the frames before the slip: the estimate holds the first calibration pose

    pose = np.degrees(load_arm().reference_poses[0])
    before = ok & (stamps < 2.0)
    assert before.sum() >= 6, stamps
    assert np.abs(angles[before] - pose).max() < 4.0, (angles[before], pose)


def test_faults_are_put_into_the_virtual_arm_only_and_say_how_they_are_written(left_model,
                                                                               tmp_path):
    calib, model = left_model
    common = ["--calib", calib, "--model", model, "-o", tmp_path / "x.csv"]
    for source, robot, fault, expected in [
            ("sim:left", "virtual", "slip:Q:3@1", "expected collision@SECONDS or slip:JOINT"),
            ("sim:left", tmp_path / "log.csv", "collision@1", "the virtual arm only"),
            (tmp_path, "virtual", "collision@1", "the simulator's cameras only")]:
        code, _, stderr = run_cli("monitor", source, *common, "--robot", robot, "--fault", fault,
                                  check=False)
        assert code != 0 and expected in stderr and "Traceback" not in stderr, stderr


def test_the_virtual_arms_faults_part_its_links_from_the_motors_that_report(arm):
    from o3dtrack.sim.virtual_arm import VirtualArm

    now = [0.0]
    virtual = VirtualArm(arm, start_deg=(90.0, 60.0, 30.0), backlash_deg=0.0,
                         clock=lambda: now[0])
    virtual.move_to((120.0, 60.0, 30.0))
    end = virtual.moving_until()
    assert end > 0.3
    now[0] = 0.3
    virtual.fault("slip", joint=2, deg=4.0)  # R's link falls 4 degrees behind its motor
    np.testing.assert_allclose(virtual.true_deg(), virtual.motor_deg() - [0, 0, 4.0])
    now[0] = 0.3 + 0.5 * (end - 0.3)
    virtual.fault("collision")  # the links stop; the motors go on to the target
    stopped = virtual.true_deg()
    now[0] = end + 1.0
    np.testing.assert_allclose(virtual.motor_deg(), [120.0, 60.0, 30.0])
    np.testing.assert_allclose(virtual.true_deg(), stopped)
    assert 90.0 < stopped[0] < 120.0 and stopped[2] == pytest.approx(26.0)


def test_monitor_judges_by_the_sequential_test_of_the_models_held_out_errors_by_default(
        rig_runs, left_model, tmp_path):
    """A model trained by this version learned its held-out errors: the monitor weighs each
    frame against them, raises nothing on the run against its own log, and alarms on a slip of
    the log; a model without them is told in one line where the test is asked for."""
    import shutil

    from o3dtrack.tracking.monitor import ALARM_NATS

    calib, model = left_model
    assert (model / "held_out_errors.npz").is_file()
    test = rig_runs / "test" / "left"
    args = ("monitor", test, "--calib", calib, "-o", tmp_path / "mon.csv", "--json-lines")
    code, stdout, stderr = run_cli(*args, "--model", model, "--robot", test / "robot_state.csv")
    assert code == 0, stderr
    assert f"alarm at {ALARM_NATS:g} nats" in stderr and "held-out errors" in stderr
    assert '"diverged"' not in stdout
    rec = Recording(test)
    slipped = lost_steps(RobotLog.from_csv(test / "robot_state.csv"), 0, 25.0,
                         rec.timestamps[3] - 0.05)
    path = tmp_path / "slipped.csv"
    np.savetxt(path, np.column_stack([slipped.times, slipped.angles]), delimiter=",",
               header="timestamp_s,alpha0_deg,alpha1_deg,alpha2_deg", comments="", fmt="%.6f")
    code, stdout, stderr = run_cli(*args, "--model", model, "--robot", path, "--exit-on-alarm",
                                   check=False)
    events = [json.loads(line) for line in stdout.splitlines() if '"event"' in line]
    assert code == 3 and events[0]["event"] == "diverged" and events[0]["joint"] == 0, stderr
    # two frames at the least; the model trained on a short run errs degrees, so a few more
    assert 4 <= events[0]["frame"] <= 8 and events[0]["evidence_nats"] >= ALARM_NATS * 0.999
    bare = tmp_path / "bare"
    shutil.copytree(model, bare)
    (bare / "held_out_errors.npz").unlink()
    code, _, stderr = run_cli(*args, "--model", bare, "--robot", test / "robot_state.csv",
                              "--thresholds", "sequential", check=False)
    assert code == 1 and "no held-out errors" in stderr and "Traceback" not in stderr
    code, _, stderr = run_cli(*args, "--model", bare, "--robot", test / "robot_state.csv",
                              "--max-frames", "2", check=False)
    assert code == 0 and "alarm above" in stderr  # thresholds, as before


def test_train_monitor_learns_the_errors_from_a_normal_run_in_place_of_the_training_runs(
        rig_runs, left_model, tmp_path):
    import shutil

    from o3dtrack.estimators.errormap import ErrorScale

    calib, model = left_model
    copy = tmp_path / "model"
    shutil.copytree(model, copy)
    before = ErrorScale.load(copy / "held_out_errors.npz")
    test = rig_runs / "test" / "left"
    code, stdout, stderr = run_cli("train", "monitor", "--model", copy, "--run", test,
                                   "--calib", calib)
    assert code == 0, stderr
    after = ErrorScale.load(copy / "held_out_errors.npz")
    manifest = json.loads((copy / "manifest.json").read_text())
    rec = Recording(test)
    assert manifest["monitor_errors"]["recordings"] == [str(test)]
    assert 0.5 * len(rec) <= manifest["monitor_errors"]["frames"] <= len(rec)
    # learned from this run's errors: its poses, not the training run's
    truth, _ = rec.state_at()
    assert len(after.error_map.poses) == manifest["monitor_errors"]["frames"]
    assert np.abs(np.degrees(after.error_map.poses) - truth[:, None, :]).max(axis=2).min(
        axis=0).max() < 1e-3
    assert len(before.error_map.poses) > 2 * len(after.error_map.poses)
    code, _, stderr = run_cli("monitor", test, "--calib", calib, "--model", copy, "-o",
                              tmp_path / "m.csv", "--robot", test / "robot_state.csv")
    assert code == 0 and "nats" in stderr, stderr
    # a run without its robot log is refused in one line, the model left as it was
    unlogged = tmp_path / "unlogged"
    shutil.copytree(test, unlogged)
    (unlogged / "robot_state.csv").unlink()
    code, _, stderr = run_cli("train", "monitor", "--model", copy, "--run", unlogged,
                              "--calib", calib, check=False)
    assert code == 1 and "robot_state.csv" in stderr and "Traceback" not in stderr, stderr
    assert len(stderr.strip().splitlines()) <= 3
    again = ErrorScale.load(copy / "held_out_errors.npz")
    np.testing.assert_array_equal(again.error_map.errors, after.error_map.errors)
