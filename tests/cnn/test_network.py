"""Voxels, the heading the network is turned to, and a small network that learns a short run."""

import json

import numpy as np
import pytest

from o3dtrack.cloud import arm_cloud
from o3dtrack.cnn.voxels import VoxelGrid, heading_of_cloud, rotate_about_z
from o3dtrack.io import Recording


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


def test_a_small_network_learns_a_short_run(rig_runs, arm, tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from o3dtrack.cnn.train import (CnnModelError, TrainConfig, load_cnn_model, predict_angles,
                                    save_cnn_model, train_cnn)

    clouds, truth = [], []
    for camera in ("left", "right"):
        rec = Recording(rig_runs / "train" / camera)
        angles, inside = rec.state_at()
        for frame in rec:
            if inside[frame.index]:
                clouds.append(arm_cloud(frame, frame.mask == 255, rec.cam2robot))
                truth.append(np.radians(angles[frame.index]))
    truth = np.array(truth)
    config = TrainConfig(epochs=12, batch_size=8, lr=3e-3, channels=(8, 16, 16, 16), block=10,
                         patience=12)
    torch.set_num_threads(2)
    result = train_cnn(clouds, truth, arm, config=config)
    predicted = predict_angles(result.net, result.coder, clouds)
    mae = np.degrees(np.abs(predicted - truth).mean(axis=0))
    guess = np.degrees(np.abs(truth - truth.mean(axis=0)).mean(axis=0))  # always the mean state
    # loose: a network that learnt nothing stays near the constant guess (15-30 deg here)
    assert (mae < 0.5 * guess).all(), (mae, guess)
    assert 1 <= result.best_epoch <= len(result.history)

    save_cnn_model(tmp_path / "cnn", result, config, {"frames": len(clouds)})
    net, coder, manifest = load_cnn_model(tmp_path / "cnn")
    assert manifest["kind"] == "cnn" and manifest["history"]
    np.testing.assert_allclose(predict_angles(net, coder, clouds[:5]), predicted[:5], atol=1e-4)  # float32
    # weights of another network shape are refused, with the model named
    manifest["network"]["channels"] = [8, 16, 16, 24]
    (tmp_path / "cnn" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CnnModelError, match="do not match"):
        load_cnn_model(tmp_path / "cnn")


@pytest.mark.parametrize("patch, channels", [(4, (4, 6, 8, 10, 5)), (8, (4, 8, 10, 5))])
def test_the_head_reads_only_active_cells_as_the_dense_head_would(patch, channels, rng):
    """ArmNet's first head layer sums the active 64 mm cells' weight columns; the flattened dense
    grid through the same Linear must give the same outputs and gradients."""
    torch = pytest.importorskip("torch")
    from o3dtrack.cnn.network import ArmNet, input_from_voxels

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


def test_train_cnn_and_track_with_it(rig_runs, left_model, tmp_path):
    """The CNN through the commands: a model directory (weights, manifest, Kalman), then track."""
    pytest.importorskip("torch")
    from conftest import run_cli

    calib, _ = left_model
    model = tmp_path / "cnn"
    # a network shape that cannot be built is refused before any cloud is made
    code, _, err = run_cli("train", "cnn", "--train", rig_runs / "train" / "left", "--calib", calib,
                           "-o", model, "--patch", "8", "--channels", "8,8", check=False)
    assert code == 2 and "Expected 4 positive stage widths" in err and not model.exists()
    _, out, _ = run_cli("train", "cnn", "--train", rig_runs / "train" / "left", "--calib", calib,
                        "-o", model, "--epochs", 2, "--batch-size", 8, "--max-minutes", 2)
    assert "best epoch" in out
    assert {p.name for p in model.iterdir()} == {"manifest.json", "weights.safetensors", "kalman.json"}
    manifest = json.loads((model / "manifest.json").read_text())
    assert manifest["kind"] == "cnn" and len(manifest["history"]) == 2
    run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model", model,
            "-o", tmp_path / "out.csv")
    rows = (tmp_path / "out.csv").read_text().splitlines()[1:]
    assert len(rows) == 12 and sum(r.split(",")[8] == "ok" for r in rows) >= 10
    # a model directory with weights of another shape is refused in one line
    manifest["network"]["channels"] = [8, 8, 8, 8]
    (model / "manifest.json").write_text(json.dumps(manifest))
    code, _, err = run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model", model,
                           "-o", tmp_path / "bad.csv", check=False)
    assert code == 1 and "do not match" in err and len(err.strip().splitlines()) == 1
