"""Voxels, the heading the network is turned to, and a small network that learns a short run."""

import json
from dataclasses import replace

import numpy as np
import pytest

from o3dtrack.estimators.cnn.train import pose_gap_deg
from o3dtrack.estimators.cnn.voxels import VoxelGrid, heading_of_cloud, rotate_about_z
from o3dtrack.io.recording import Recording
from o3dtrack.tracking.monitor import TAIL_FACTOR, TAIL_MIN_FRAMES, Thresholds
from o3dtrack.vision.cloud import arm_cloud

from conftest import thread_share


def _skeleton_cloud(arm, angles, rng, n=600, noise=0.003):
    """Points along the moving links (and a blob for the base), like an arm cloud."""
    nodes = arm.nodes_from_angles(angles)
    edge = rng.integers(1, 4, n)
    t = rng.random(n)[:, None]
    points = nodes[edge] + t * (nodes[edge + 1] - nodes[edge])
    base = rng.normal(0, 0.03, (100, 3)) * [1, 1, 0.5] + [0, 0, 0.05]
    return np.concatenate([points + rng.normal(0, noise, points.shape), base])


def test_voxels_are_unique_and_hold_their_points(arm, rng):
    grid = VoxelGrid.for_arm(arm)
    points = rng.uniform(grid.origin, grid.origin + grid.size * grid.voxel, (2000, 3))
    points = np.concatenate([points, points[:100] + 1e-5])  # some land in the same voxel
    ijk = grid.voxels_from_cloud(np.concatenate([points, [[5.0, 0, 0]]]))  # one far outside
    assert len(np.unique(ijk, axis=0)) == len(ijk) <= len(points)
    assert (ijk >= 0).all() and (ijk < grid.size).all()
    # every point lies within its voxel: the nearest voxel centre is at most half a diagonal away
    from scipy.spatial import cKDTree

    d, _ = cKDTree(grid.centres(ijk)).query(points)
    assert d.max() <= np.sqrt(3) / 2 * grid.voxel + 1e-12


@pytest.mark.parametrize("b_deg", [25.0, 60.0, 90.0, 135.0, 172.0])
def test_heading_of_cloud_follows_the_base_angle(arm, rng, b_deg):
    for l_deg, r_deg in [(60.0, 30.0), (120.0, 30.0), (90.0, 0.0)]:
        angles = np.radians([b_deg, l_deg, r_deg])
        heading = heading_of_cloud(_skeleton_cloud(arm, angles, rng), 1.5 * arm.link_radii[0])
        assert abs(np.degrees(heading) - b_deg) < 2.0
    turned = rotate_about_z(_skeleton_cloud(arm, angles, rng), np.radians(-10))
    assert abs(np.degrees(heading_of_cloud(turned, 0.07)) - (b_deg - 10)) < 2.0


@pytest.mark.slow
def test_a_small_network_learns_a_short_run(rig_runs, arm, tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from o3dtrack.errors import ModelError
    from o3dtrack.estimators.cnn.train import TrainConfig
    from o3dtrack.tracking.models import CnnModel

    clouds, truth = [], []
    for camera in ("left", "right"):
        rec = Recording(rig_runs / "train" / camera)
        angles, inside = rec.state_at()
        for frame in rec:
            if inside[frame.index]:
                clouds.append(arm_cloud(frame, frame.mask == 255, rec.cam2robot))
                truth.append(np.radians(angles[frame.index]))
    truth = np.array(truth)
    left = Recording(rig_runs / "train" / "left")  # its run, in order, for the smoother
    angles, inside = left.state_at()
    run = ([arm_cloud(f, f.mask == 255, left.cam2robot) for f in left], left.timestamps,
           np.where(inside[:, None], np.radians(angles), np.nan))
    config = TrainConfig(epochs=12, batch_size=8, lr=3e-3, channels=(8, 16, 16, 16), block=10,
                         patience=12)
    torch.set_num_threads(thread_share())
    model = CnnModel(arm, config=config).fit(clouds, truth, run=run)
    predicted = model.predict(clouds)
    mae = np.degrees(np.abs(predicted - truth).mean(axis=0))
    guess = np.degrees(np.abs(truth - truth.mean(axis=0)).mean(axis=0))  # always the mean state
    # loose: a network that learnt nothing stays near the constant guess (15-30 deg here)
    assert (mae < 0.5 * guess).all(), (mae, guess)
    assert 1 <= model.training_["best_epoch"] <= len(model.training_["history"])

    model.save(tmp_path / "cnn", training={"frames": len(clouds)})
    loaded = CnnModel.load(tmp_path / "cnn", arm)
    manifest = json.loads((tmp_path / "cnn" / "manifest.json").read_text())
    assert manifest["kind"] == "cnn" and manifest["history"] and manifest["training"]["frames"]
    np.testing.assert_allclose(loaded.predict(clouds[:5]), predicted[:5], atol=1e-4)  # float32
    # the run's divergence tail, for the monitor: the largest joint error of the online-filtered
    # estimates against the robot's log put through the same filter, near the top of its frames
    tail = loaded.training_["train_divergence_tail"]
    assert tail == model.training_["train_divergence_tail"] == manifest["train_divergence_tail"]
    filtered, echoed = model.smoother_.filter_echoed(model.predict_run(run[0]), run[2], run[1])
    largest = np.degrees(np.abs(filtered - echoed).max(axis=1))
    largest = largest[np.isfinite(largest)]
    assert TAIL_MIN_FRAMES <= tail["frames"] <= len(largest)  # less any the screening drops
    assert np.percentile(largest, 95) <= tail["deg"] <= largest.max()
    assert Thresholds.for_model(loaded, arm, measure="tail").deg == pytest.approx(
        TAIL_FACTOR * tail["deg"])
    # trained on from the trained network, at its share of the peak rate, it keeps what it knew:
    # its validation error stays near its start's (at the full rate, the warm-up's steps take it
    # to 1.3 times that here, and the fused network's on the demo's runs to twice its first epoch's)
    from o3dtrack.estimators.cnn.train import train_cnn

    again = train_cnn(clouds, truth, arm, config=replace(config, epochs=3), initial=loaded.net_)
    assert again.peak_lr == pytest.approx(config.start_lr_share * config.lr)
    start = np.mean(model.training_["best_val_mae_deg"])
    worst = max(np.mean(epoch["val_mae_deg"]) for epoch in again.history)
    assert worst < 1.2 * start, (again.history, start)
    # weights of another network shape are refused, with the model named
    manifest["network"]["channels"] = [8, 16, 16, 24]
    (tmp_path / "cnn" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="do not match"):
        CnnModel.load(tmp_path / "cnn", arm)


@pytest.mark.parametrize("patch, channels", [(4, (4, 6, 8, 10, 5)), (8, (4, 8, 10, 5))])
def test_the_head_reads_only_active_cells_as_the_dense_head_would(patch, channels, rng):
    """ArmNet's first head layer sums the active 64 mm cells' weight columns; the flattened dense
    grid through the same Linear must give the same outputs and gradients."""
    torch = pytest.importorskip("torch")
    from o3dtrack.estimators.cnn.network import ArmNet, input_from_voxels

    grid_size = (200, 130, 150)
    net = ArmNet(grid_size, channels, patch=patch).double()
    voxels = [np.unique(rng.integers(0, 120, size=(300, 3)), axis=0) for _ in range(3)]
    x = input_from_voxels(voxels, grid_size, dtype=torch.float64)
    x.features.requires_grad_()
    fast = net(x)
    dense = net.head(net.stages(x).dense(net.dense_shape))
    torch.testing.assert_close(fast, dense, atol=1e-12, rtol=0)
    weight = net.head[1].weight
    g_fast = torch.autograd.grad(fast.sum(), (x.features, weight), retain_graph=True)
    g_dense = torch.autograd.grad(dense.sum(), (x.features, weight))
    for a, b in zip(g_fast, g_dense):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="stage widths"):
        ArmNet(grid_size, channels[:-1], patch=patch)


def test_the_box_holds_the_arm_pointing_along_x(arm, rng):
    grid = VoxelGrid.for_arm(arm)
    high = grid.origin + grid.size * grid.voxel
    for l_deg, r_deg in [(134.0, 30.0), (30.0, 0.0), (90.0, -4.0), (60.0, 110.0)]:
        nodes = arm.nodes_from_angles(np.radians([90.0, l_deg, r_deg]))
        assert (nodes >= grid.origin).all() and (nodes <= high).all(), (l_deg, r_deg)


def test_the_bending_reach_is_the_gap_between_the_runs_poses(arm):
    # a run along lines of L 10 deg apart, R swept finely along each: a pose in the run's range
    # lies 0-5 deg from the nearest line, 2.5 deg at the median
    lines = np.radians(np.arange(40.0, 101.0, 10.0))
    sweep = np.radians(np.arange(10.0, 60.01, 0.25))
    angles = np.array([(np.pi / 2, l, r) for l in lines for r in sweep])
    assert pose_gap_deg(angles, arm) == pytest.approx(2.5, abs=0.25)
    # lines twice as far apart, twice the gap
    assert pose_gap_deg(angles[np.isin(angles[:, 1], lines[::2])], arm) == \
        pytest.approx(5.0, abs=0.5)


def test_a_network_to_start_from_must_be_of_the_trainings_shape(arm, rng):
    from o3dtrack.errors import TrainingError
    from o3dtrack.estimators.cnn.network import ArmNet, CloudCoder
    from o3dtrack.estimators.cnn.train import TrainConfig, train_cnn

    clouds = [rng.uniform(0.1, 0.2, (300, 3)) for _ in range(64)]
    angles = np.tile(np.radians([90.0, 60.0, 30.0]), (64, 1))
    other = ArmNet(CloudCoder.for_arm(arm).grid.size, (8, 16, 16, 16))
    with pytest.raises(TrainingError, match=r"stages \[8, 16, 16, 16\] .* \[16, 32, 48, 32\]"):
        train_cnn(clouds, angles, arm, config=TrainConfig(epochs=1), initial=other)
