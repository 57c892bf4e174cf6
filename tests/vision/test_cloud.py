import numpy as np
import open3d as o3d
import pytest

from o3dtrack.io.recording import Recording
from o3dtrack.sim.scene import ArmSurface
from o3dtrack.sim.simulate import make_trajectory
from o3dtrack.vision.cloud import arm_cloud, check_transform, mean_distance, points_from_depth


def test_points_from_depth_inverts_the_pinhole(rng):
    K = np.array([[384.0, 0, 320], [0, 384.0, 240], [0, 0, 1]])
    depth = rng.integers(300, 2000, (480, 640)).astype(np.uint16)
    depth[::7] = 0
    points = points_from_depth(depth, K, 1000.0, depth_max=1.5)
    assert np.all(points[:, 2] < 1.5) and np.all(points[:, 2] > 0)
    uv = points[:, :2] / points[:, 2:] * 384.0 + [320, 240]
    np.testing.assert_allclose(uv, np.rint(uv), atol=1e-9)  # lands on pixel indices
    ref = o3d.t.geometry.PointCloud.create_from_depth_image(
        o3d.t.geometry.Image(depth), o3d.core.Tensor(K), depth_scale=1000.0, depth_max=1.5)
    ours, theirs = points, ref.point.positions.numpy().astype(float)
    order = lambda p: p[np.lexsort(np.round(p, 4).T)]  # noqa: E731  (Open3D's order is threaded)
    np.testing.assert_allclose(order(theirs), order(ours), atol=1e-5)


def test_check_transform():
    with pytest.raises(ValueError, match=r"Expected \(4, 4\) transform, got \(3, 4\)"):
        check_transform(np.eye(4)[:3])
    bad = np.eye(4)
    bad[0, 0] = -1
    with pytest.raises(ValueError, match="det"):
        check_transform(bad)
    turned = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    turned[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    turned[:3, 3] = [0.3, -1.2, 0.5]
    np.testing.assert_array_equal(check_transform(turned + 1e-8), turned + 1e-8)  # rounding passes
    scaled = turned.copy()
    scaled[:3, :3] *= 1.001
    with pytest.raises(ValueError, match="orthogonal"):
        check_transform(scaled)
    lifted = turned.copy()
    lifted[3, 2] = 1e-3
    with pytest.raises(ValueError, match=r"last row \(0, 0, 0, 1\)"):
        check_transform(lifted)


def test_arm_cloud_lies_on_the_arm(rig_runs, arm):
    rec = Recording(rig_runs / "test" / "right")
    squares = make_trajectory("squares", arm, toward_deg=60.0)
    frame = rec.frame(4)
    points = arm_cloud(frame, frame.mask == 255, rec.cam2robot)
    assert 1500 < len(points) < 15000  # the paper: 3000-5000 arm points per frame at about 1 m
    mesh = ArmSurface(arm).moving(squares.angles_at(frame.timestamp)[0])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    noise = 1.0 ** 2 * 0.08 / (384 * 0.05)  # D435 RMS at 1 m
    assert np.median(dist) < 2 * noise
    assert np.percentile(dist, 95) < 0.02  # flying pixels removed


def test_two_cameras_overlap_in_the_robot_frame(rig_runs):
    frames, poses = [], []
    for name in ("left", "right"):
        rec = Recording(rig_runs / "test" / name)
        frames.append(rec.frame(6))
        poses.append(rec.cam2robot)

    def overlap(right_pose):
        a = arm_cloud(frames[0], frames[0].mask == 255, poses[0])
        b = arm_cloud(frames[1], frames[1].mask == 255, right_pose)
        return (mean_distance(a, b) + mean_distance(b, a)) / 2

    # the cameras see different sides of the links: within a link's width of each other
    true = overlap(poses[1])
    assert true < 0.012
    shifted = poses[1].copy()
    shifted[:3, 3] += [0.0, 0.0, 0.010]
    assert overlap(shifted) > true + 0.0015  # a 10 mm calibration error shows
