"""Several cameras as one observer: frames matched in time, clouds merged, one estimate."""

import shutil

import numpy as np
import pytest

from o3dtrack.estimators.combine import combine_estimates
from o3dtrack.io.matching import MatchedSources, match_times
from o3dtrack.io.recording import Frame, Recording
from o3dtrack.io.sources import Source
from o3dtrack.vision.cloud import fuse_clouds

from conftest import run_cli


def test_times_match_to_the_nearest_within_half_an_interval():
    primary = np.arange(10) / 30.0
    other = primary + 0.004
    other = np.delete(other, 4)  # a dropped frame
    other[6] += 0.017  # one 21 ms late: more than half an interval off, and the next is nearer
    match = match_times(primary, other)
    expected = [0, 1, 2, 3, -1, 4, 5, -1, 7, 8]
    assert match.tolist() == expected


class _Stamps(Source):
    def __init__(self, name, stamps):
        super().__init__(name)
        self.stamps, self.length = stamps, len(stamps)

    def __iter__(self):
        empty = np.zeros((2, 2), np.uint16)
        for i, t in enumerate(self.stamps):
            yield Frame(i, float(t), np.zeros((2, 2, 3), np.uint8), empty, np.eye(3), 1000.0)


def test_sources_are_matched_as_they_stream_and_the_left_overs_counted():
    first = np.arange(12) / 30.0
    second = np.concatenate([first[:5] + 0.003, first[5:8] + 0.001, [first[7] + 0.01]])
    matched = MatchedSources([_Stamps("a", first), _Stamps("b", second)])
    steps = list(matched)
    assert [s.index for s in steps] == list(range(12))
    got = [None if s.frames[1] is None else s.frames[1].index for s in steps]
    # b's last frame is 10 ms after step 7, which has a nearer one (1 ms): left over
    assert got == [0, 1, 2, 3, 4, 5, 6, 7, None, None, None, None]
    assert matched.report.matched == [8] and matched.report.unmatched == [1]
    assert matched.report.tolerance == pytest.approx(0.5 / 30.0)


def test_fused_clouds_count_what_both_see_once_and_trust_the_nearer_camera(rng):
    near, far = np.eye(4), np.eye(4)
    far[2, 3] = -1.0  # one metre farther back along the same axis
    surface = np.stack(np.meshgrid(np.arange(0, 0.1, 0.002), np.arange(0, 0.1, 0.002)),
                       -1).reshape(-1, 2)
    spacing = 2.0 / 384  # the coarser (far) camera's pixel spacing: the voxel
    depth = 192.5 * spacing  # about 1 m, in the middle of a voxel
    truth = np.column_stack([surface, np.full(len(surface), depth)])
    seen_near = truth + [0, 0, 0.001]   # the near camera 1 mm off, the far one 2 mm the other way
    seen_far = truth - [0, 0, 0.002]
    fused = fuse_clouds([seen_near, seen_far], [near, far], [384.0, 384.0])
    assert len(fused) < 0.5 * len(truth)
    # weights 1/sigma^2 with sigma ~ Z^2: the near camera (Z = 1 m) counts 16 times the far (2 m)
    expected = depth + (16 * 0.001 - 0.002) / 17
    assert np.median(fused[:, 2]) == pytest.approx(expected, abs=2e-4)


def test_two_cameras_track_as_one_and_a_camera_that_stops_leaves_the_other(rig_runs, left_model,
                                                                           right_calib, tmp_path):
    calib, model = left_model
    test = rig_runs / "test"
    out = tmp_path / "fused.csv"
    _, _, stderr = run_cli("track", test / "left", test / "right", "--calib", calib, "--calib",
                           right_calib, "--model", model, "-o", out)
    assert "right: 12 frames matched, 0 unmatched" in stderr
    lines = out.read_text().splitlines()
    assert lines[0].split(",")[10] == "cameras"
    rows = [line.split(",") for line in lines[1:]]
    assert [r[10] for r in rows] == ["left+right"] * 12
    truth, _ = Recording(test / "left").state_at()
    angles = np.array([[float(v) for v in r[2:5]] for r in rows])
    # frames 10 s apart from a model of a 40x-fast grid, as in the single-camera loop test
    assert np.abs(angles - truth).mean() < 5.0

    # the right camera's recording stops after 5 frames
    cut = tmp_path / "right"
    shutil.copytree(test / "right", cut)
    stamps = (cut / "frames.csv").read_text().splitlines()
    (cut / "frames.csv").write_text("\n".join(stamps[:6]) + "\n")
    for folder in ("color", "depth", "masks"):
        for f in sorted((cut / folder).iterdir())[5:]:
            f.unlink()
    run_cli("track", test / "left", cut, "--calib", calib, "--calib", right_calib, "--model",
            model, "-o", out)
    cameras = [line.split(",")[10] for line in out.read_text().splitlines()[1:]]
    assert cameras == ["left+right"] * 5 + ["left"] * 7


def test_estimates_combine_by_their_spreads_and_a_lost_one_is_left_out():
    spreads = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [1.0, 1.0, 1.0]])
    estimates = np.array([[10.0, 0.0, 5.0], [12.0, 0.0, 5.0], [10.5, 30.0, 5.0]])
    combined = combine_estimates(estimates, spreads)
    # angle 0: all three within 3 spreads of the median (10.5): weights 1, 1/4, 1
    assert combined[0] == pytest.approx((10.0 + 12.0 / 4 + 10.5) / 2.25)
    # angle 1: the third is 30 spreads off the median (0): the other two, weighted
    assert combined[1] == pytest.approx(0.0)
    assert combined[2] == pytest.approx(5.0)
    # a fit far better than the other, off the median by half their difference: kept
    assert combine_estimates([[0.0] * 3, [2.0] * 3], [[0.3] * 3, [1.5] * 3]) == \
        pytest.approx([2.0 / 2.25 / (1 / 0.09 + 1 / 2.25)] * 3)
    # two that disagree beyond their spreads: both kept, weighted
    assert combine_estimates([[0.0] * 3, [10.0] * 3], [[1.0] * 3, [1.0] * 3]) == \
        pytest.approx([5.0] * 3)


def test_each_estimate_counts_by_its_error_near_the_pose(rng):
    from types import SimpleNamespace

    from o3dtrack.estimators.combine import combine_at_pose
    from o3dtrack.estimators.errormap import ErrorMap

    def sweep(n):
        return np.stack([np.linspace(0.3, 2.8, n), rng.uniform(0.6, 2.2, n),
                         rng.uniform(0.0, 1.2, n)], axis=1)

    def seen(poses):
        # one camera errs 0.3 degrees where the base angle is small, 1.5 where it is large;
        # the other the other way round
        low = (poses[:, 0] < 1.5)[:, None]
        scale = [np.where(low, 0.3, 1.5), np.where(low, 1.5, 0.3)]
        return [poses + np.radians(s) * rng.standard_normal(poses.shape) for s in scale]

    train = sweep(3000)
    models = [SimpleNamespace(spread_at=ErrorMap.fit(train, fits - train).spread)
              for fits in seen(train)]
    test = sweep(1000)
    fits = np.stack(seen(test), axis=1)
    by_pose = np.array([combine_at_pose(f, models) for f in fits])
    # the same two fits by their overall spreads, the same for both
    overall = [m.spread_at([50.0] * 3) for m in models]
    by_run = np.array([combine_estimates(f, overall) for f in fits])
    # inverse-variance weights by pose: 0.29 degrees; equal weights: 0.76
    assert np.degrees(np.abs(by_pose - test).mean()) < 0.6 * np.degrees(np.abs(by_run - test).mean())


@pytest.mark.slow
def test_a_fused_graph_model_keeps_a_model_per_camera_and_combines_them(rig_runs, left_model,
                                                                        right_calib, tmp_path,
                                                                        arm):
    from o3dtrack.tracking.models import load_model

    calib, _ = left_model
    train, test = rig_runs / "train", rig_runs / "test"
    model_dir = tmp_path / "fused"
    _, stdout, _ = run_cli("train", "graph", "--train", train / "left", "--train", train / "right",
                           "--calib", calib, "--calib", right_calib, "-o", model_dir)
    assert "with a model per camera (members/0-1)" in stdout and "its error by pose" in stdout
    model = load_model(model_dir, arm)
    assert len(model.members_) == 2 and model.spread is not None
    assert all(m.spread is not None and not m.members_ for m in model.members_)
    # each weighs its estimates by the errors of its own training fits at the pose
    assert model.error_map_ is not None and all(m.error_map_ is not None for m in model.members_)
    # each camera's model learned from that camera alone
    assert not np.allclose(model.members_[0].viewpoint_, model.members_[1].viewpoint_)
    out = tmp_path / "fused.csv"
    run_cli("track", test / "left", test / "right", "--calib", calib, "--calib", right_calib,
            "--model", model_dir, "-o", out)
    rows = [line.split(",") for line in out.read_text().splitlines()[1:]]
    assert [r[10] for r in rows] == ["left+right"] * 12
    truth, _ = Recording(test / "left").state_at()
    angles = np.array([[float(v) for v in r[2:5]] for r in rows])
    # frames 10 s apart from a model of a 40x-fast grid, as in the single-camera loop test
    assert np.abs(angles - truth).mean() < 5.0
    # the sources in the other order: each camera still gets the model trained from it
    from o3dtrack.tracking.trackers import FusedTracker
    from o3dtrack.vision.camera import Camera

    swapped = FusedTracker(model, [Camera.load(right_calib, arm), Camera.load(calib, arm)])
    assert [t.model for t in swapped.members] == model.members_[::-1]


def test_one_calibration_per_source_and_no_camera_twice(rig_runs, left_model, tmp_path):
    calib, model = left_model
    test = rig_runs / "test"
    code, _, stderr = run_cli("track", test / "left", test / "right", "--calib", calib,
                              "--model", model, "-o", tmp_path / "x.csv", check=False)
    assert code == 2 and "one --calib per source" in stderr
    code, _, stderr = run_cli("track", test / "left", test / "left", "--calib", calib, "--calib",
                              calib, "--model", model, "-o", tmp_path / "x.csv", check=False)
    assert code == 2 and "the same camera" in stderr
    code, _, stderr = run_cli("bench", "monitor", "--test", test / "left", "--test", test / "right",
                              "--calib", calib, "--model", model, check=False)
    assert code == 2 and "one --calib per --test recording" in stderr


def test_a_cross_check_sees_a_camera_shifted_off_its_calibration(rig_runs, left_model,
                                                                  right_calib, tmp_path, arm):
    import json

    from o3dtrack.vision.camera import Camera
    from o3dtrack.vision.cross_check import cross_check

    calib, _ = left_model
    recs = [Recording(rig_runs / "test" / name) for name in ("left", "right")]
    cameras = [Camera.load(calib, arm), Camera.load(right_calib, arm)]
    agreed = cross_check(recs, cameras, frames=6)
    assert agreed.frames >= 4 and np.linalg.norm(agreed.offset_mm) < 3.0
    # the right camera's calibration 5 mm off along x: its points move +5 mm
    shifted = tmp_path / "right.json"
    data = json.loads(right_calib.read_text())
    data["cam2robot"][0][3] += 0.005
    shifted.write_text(json.dumps(data))
    shutil.copy(right_calib.with_name("right.background.npz"), tmp_path)
    off = cross_check(recs, [cameras[0], Camera.load(shifted, arm)], frames=6)
    assert off.offset_mm[0] < agreed.offset_mm[0] - 2.0
    assert off.distance_mm > agreed.distance_mm
    code, stdout, _ = run_cli("calibrate", "--check", calib, "--check", shifted,
                              recs[0].path, recs[1].path)
    assert "mm apart where both see it" in stdout


def test_a_fused_training_needs_the_cameras_of_one_run(rig_runs, left_model, tmp_path):
    calib, _ = left_model
    code, _, stderr = run_cli("train", "cnn", "--train", rig_runs / "train" / "left", "--calib",
                              calib, "-o", tmp_path / "m", "--fused", check=False)
    assert code == 2 and "--fused needs two or more" in stderr


def test_bench_fusion_scores_each_camera_and_the_fused_cloud(rig_runs, left_model, right_calib):
    calib, model = left_model
    test = rig_runs / "test"
    _, stdout, _ = run_cli("bench", "fusion", "--test", test / "left", "--test", test / "right",
                           "--calib", calib, "--calib", right_calib, "--model", model,
                           "--model", model, "--fused", model)
    rows = {line.split()[0]: line.split() for line in stdout.splitlines()
            if line.split() and line.split()[0] in ("left", "right", "left+right")}
    assert set(rows) == {"left", "right", "left+right"}
    # frames 10 s apart from a model of a 40x-fast grid: a few degrees, finite
    assert all(0 < float(r[1]) < 5.0 for r in rows.values())
    assert "fused / better single camera" in stdout


def test_a_cnn_keeps_its_validation_spread_per_camera_for_its_members(arm, rng, monkeypatch):
    from o3dtrack.errors import ModelError
    from o3dtrack.estimators.cnn import train
    from o3dtrack.tracking.models import CnnModel

    n = 2000
    truth = rng.uniform(-1.0, 1.0, (n, 3))
    sources = np.repeat([0, 1], n // 2)
    sigma = np.where(sources == 0, 0.5, 2.0)  # degrees: the second camera sees the arm worse
    predicted = truth + np.radians(sigma)[:, None] * rng.standard_normal((n, 3))

    def trained(clouds, angles, arm, **_):
        val = np.arange(4, n, 5)
        return train.TrainResult(None, None, best_epoch=1, stopped="all epochs", val_index=val,
                                 val_predicted=predicted[val])

    monkeypatch.setattr(train, "train_cnn", trained)
    model = CnnModel(arm).fit([np.zeros((1, 3))] * n, truth, sources=sources)
    near, far = model.for_camera(0, [1.0, 0, 0]), model.for_camera(1, [0, 1.0, 0])
    # the robust spread of each camera's own validation errors: its noise, not the other's
    np.testing.assert_allclose(np.degrees(near.spread), 0.5, rtol=0.25)
    np.testing.assert_allclose(np.degrees(far.spread), 2.0, rtol=0.25)
    assert 0.5 < np.degrees(model.spread).mean() < 2.0
    assert near.viewpoint_.tolist() == [1.0, 0, 0] and model.viewpoint_ is None
    # and each camera's map of its errors over the poses: the same noise at every pose
    for member, sigma in ((near, 0.5), (far, 2.0)):
        np.testing.assert_allclose(np.degrees(member.spread_at(truth[0])), sigma, rtol=0.3)
    with pytest.raises(ModelError, match="no validation frames of training camera 3"):
        model.for_camera(2, [0, 0, 1.0])


@pytest.mark.slow
def test_a_fused_cnn_runs_the_cameras_network_on_each_camera_and_combines(rig_runs, left_model,
                                                                         right_calib, tmp_path,
                                                                         arm, monkeypatch):
    from o3dtrack.io.matching import MatchedSources
    from o3dtrack.io.sources import FolderSource
    from o3dtrack.tracking import monitor
    from o3dtrack.tracking.models import load_model
    from o3dtrack.tracking.trackers import FusedTracker, make_tracker
    from o3dtrack.vision.camera import Camera

    pytest.importorskip("torch")
    # the short training run, less the frames the barely trained network's screening drops, is
    # fewer frames than a tail needs
    monkeypatch.setattr(monitor, "TAIL_MIN_FRAMES", 50)
    from o3dtrack.estimators.cnn import train as cnn_train

    started, train_cnn = [], cnn_train.train_cnn

    def spy(clouds, angles, arm, *, initial=None, **options):
        started.append(None if initial is None else
                       {k: v.numpy().copy() for k, v in initial.state_dict().items()})
        return train_cnn(clouds, angles, arm, initial=initial, **options)

    monkeypatch.setattr(cnn_train, "train_cnn", spy)
    calib, _ = left_model
    train, test = rig_runs / "train", rig_runs / "test"
    model_dir = tmp_path / "fused"
    _, stdout, stderr = run_cli("train", "cnn", "--train", train / "left", "--train",
                                train / "right", "--calib", calib, "--calib", right_calib, "-o",
                                model_dir, "--fused", "--epochs", "4", "--batch-size", "8",
                                "--channels", "8,16,16,16")
    assert "members/0-1" in stdout
    assert "the network of each camera's own clouds" in stderr
    model = load_model(model_dir, arm)
    cameras = [Camera.load(calib, arm), Camera.load(right_calib, arm)]
    assert len(model.members_) == 2 and model.spread is not None
    for member, camera in zip(model.members_, cameras):
        np.testing.assert_allclose(member.viewpoint_, camera.cam2robot[:3, 3], atol=1e-6)
        assert member.spread is not None and not member.members_
    # one network of the cameras' own clouds, kept once per camera
    cloud = cameras[0].cloud(next(iter(Recording(test / "left"))))
    np.testing.assert_allclose(model.members_[0].predict([cloud]),
                               model.members_[1].predict([cloud]), atol=1e-6)
    assert not np.allclose(model.predict([cloud]), model.members_[0].predict([cloud]))
    # the fused network started from the members' network as trained
    members_call, fused_call = started
    assert members_call is None
    for name, weight in model.members_[0].net_.state_dict().items():
        np.testing.assert_array_equal(fused_call[name], weight.numpy(), err_msg=name)
    # and went on at a share of the peak rate
    from o3dtrack.estimators.cnn.train import TrainConfig

    assert model.members_[0].training_["peak_lr"] == pytest.approx(TrainConfig().lr)
    assert model.training_["peak_lr"] == pytest.approx(TrainConfig().start_lr_share *
                                                       TrainConfig().lr)

    # each step: the fused network's estimate combined with each camera's network's, by their
    # validation errors near the pose
    assert model.error_map_ is not None and all(m.error_map_ is not None for m in model.members_)
    from o3dtrack.estimators.combine import combine_at_pose

    tracker = FusedTracker(model, cameras)
    fused_alone = make_tracker(model, cameras[0])
    own = [make_tracker(m, c) for m, c in zip(model.members_, cameras)]
    steps = list(MatchedSources([FolderSource(test / "left"), FolderSource(test / "right")]))[:4]
    for step in steps:
        points, result = tracker.track(step)
        clouds = [c.cloud(f) for c, f in zip(cameras, step.frames)]
        estimates = [fused_alone.estimate(points).angles] + \
            [t.estimate(c).angles for t, c in zip(own, clouds)]
        np.testing.assert_allclose(result.angles,
                                   combine_at_pose(estimates, [model] + model.members_),
                                   atol=1e-6)
    # the sources in the other order: each camera still gets its own spread
    swapped = FusedTracker(model, cameras[::-1])
    assert [t.model for t in swapped.members] == model.members_[::-1]

    # the divergence tail fixed thresholds may take: that of the combined estimates the tracker
    # gives over the training run, each frame's own (before the filter), as the monitor judges
    # them against the robot's log
    from o3dtrack.experiments.faults import replay, run_steps, run_tracker

    tail = model.training_["train_divergence_tail"]
    recordings = [Recording(train / "left"), Recording(train / "right")]
    results, _ = run_tracker(tracker, run_steps(recordings), None,
                             monitor.Monitor(arm, None, None))
    judge = monitor.Monitor(arm, monitor.RobotLog(*recordings[0].robot_state),
                            monitor.Thresholds(deg=np.inf, mm=np.inf))
    checks = replay(judge, recordings[0].timestamps, results)
    largest = np.array([c.values[3] for c in checks if c.values[3] is not None])
    assert abs(tail["frames"] - len(largest)) <= 2
    # (the clouds the tracker makes may differ from the training's by a point or two)
    assert tail["deg"] == pytest.approx(np.percentile(largest, tail["percentile"]), rel=0.1)
    # the monitor takes it with --thresholds tail; by default, the sequential test of the
    # validation frames' errors
    args = ("monitor", test / "left", test / "right", "--calib", calib, "--calib", right_calib,
            "--model", model_dir, "-o", tmp_path / "watch.csv", "--robot",
            test / "left" / "robot_state.csv", "--max-frames", "2")
    code, _, stderr = run_cli(*args, "--thresholds", "tail", check=False)
    assert code == 0, stderr
    assert f"alarm above {monitor.TAIL_FACTOR * tail['deg']:.2f} deg" in stderr
    code, _, stderr = run_cli(*args, check=False)
    assert code == 0 and f"alarm at {monitor.ALARM_NATS:g} nats" in stderr, stderr
