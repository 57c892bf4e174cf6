import hashlib

import numpy as np
import open3d as o3d
import pytest

from o3dtrack.arm.model import azimuth_deg
from o3dtrack.io.recording import Recording, RecordingWriter
from o3dtrack.sim.camera import NoiseModel
from o3dtrack.sim.scene import ArmSurface
from o3dtrack.sim.simulate import LOG_PERIOD, _write_log, default_rig, make_trajectory, simulate


@pytest.fixture(scope="module")
def squares_run(tmp_path_factory, arm):
    out = tmp_path_factory.mktemp("sim")
    rig = default_rig()
    motion = make_trajectory("squares", arm, toward_deg=azimuth_deg(rig[0]), duration=60.0)
    simulate(out, motion, frames=8, fps=1.0, noise=NoiseModel.none(), seed=3)
    return out, motion


def test_rig_matches_the_paper(arm):
    left, right = default_rig()
    for cam in (left, right):
        assert np.linalg.norm(cam.cam2robot[:2, 3]) == pytest.approx(0.95, abs=0.1)
        R = cam.cam2robot[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    angle = np.degrees(np.arccos(left.cam2robot[:2, 3] @ right.cam2robot[:2, 3] / 0.95 ** 2))
    assert angle == pytest.approx(60.0, abs=1.0)


def test_squares_point_the_arm_at_the_left_camera(arm):
    left = default_rig()[0]
    motion = make_trajectory("squares", arm, toward_deg=azimuth_deg(left))
    b = np.degrees(motion.angles_at(np.linspace(0, motion.duration, 2000))[:, 0])
    assert np.mean(np.abs(b - azimuth_deg(left)) < 1.0) > 0.15


def test_recordings_are_complete_and_open3d_reads_them(squares_run):
    out, _ = squares_run
    for name in ("left", "right"):
        rec = Recording(out / name)
        assert len(rec) == 8 and rec.cam2robot is not None and rec.mask_files is not None
        intrinsic = o3d.io.read_pinhole_camera_intrinsic(str(out / name / "intrinsic.json"))
        assert intrinsic.width == 640 and intrinsic.intrinsic_matrix[0, 0] == pytest.approx(384.0)
        depth = np.asarray(o3d.io.read_image(str(rec.depth_files[4])))
        assert depth.dtype == np.uint16 and (depth > 0).mean() > 0.5
        _, inside = rec.state_at()
        assert inside.all()


def test_masks_agree_with_the_rendered_arm(squares_run, arm):
    out, motion = squares_run
    surface = ArmSurface(arm)
    for name in ("left", "right"):
        rec = Recording(out / name)
        for i in (1, 5):
            frame = rec.frame(i)
            angles = motion.angles_at(frame.timestamp)[0]
            mesh = surface.moving(angles)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
            points, labels = _back_project(frame, rec.cam2robot)
            dist = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
            arm_px = labels == 255
            assert 1500 < arm_px.sum() < 15000  # the paper's 3000-5000 points at about 1 m
            # noise off: a labelled pixel lies on the arm's surface to the 1 mm quantisation
            assert np.percentile(dist[arm_px], 99) < 0.002
            assert np.mean(dist[~arm_px] > 0.003) > 0.999


def _back_project(frame, cam2robot):
    v, u = np.nonzero(frame.depth)
    z = frame.depth[v, u] / frame.depth_scale
    K = frame.K
    p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return p @ cam2robot[:3, :3].T + cam2robot[:3, 3], frame.mask[v, u]


@pytest.mark.parametrize("kind", ["squares", "grid"])
def test_interpolated_log_gives_true_angles(tmp_path, arm, kind):
    """robot_state.csv at 5 Hz, interpolated to frame times, matches the motion to 0.1 deg."""
    motion = make_trajectory(kind, arm, toward_deg=60.0)
    stamps = np.sort(np.random.default_rng(0).uniform(0.1, motion.duration - 0.1, 400))
    with RecordingWriter(tmp_path / "rec", np.eye(3), 2, 2) as writer:
        for t in stamps:
            writer.write_frame(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint16), t)
        _write_log(writer, motion, stamps[-1] + LOG_PERIOD, np.random.default_rng(1))
    angles, inside = Recording(tmp_path / "rec").state_at()
    assert inside.all()
    truth = np.degrees(motion.angles_at(stamps))
    assert np.abs(angles - truth).max() < 0.1


def test_trajectories_stay_within_limits(arm):
    for kind in ("grid", "squares"):
        motion = make_trajectory(kind, arm, toward_deg=60.0)
        states = motion.angles_at(np.linspace(0, motion.duration, 5000))
        assert arm.within_limits(states).all()
        assert arm.nodes_from_angles(states)[:, 2:, 2].min() > 0.0
    grid = make_trajectory("grid", arm)
    b, l, r = np.degrees(grid.knots).T
    assert np.ptp(b) >= 120 and np.ptp(l) >= 80 and np.ptp(r) >= 60


def test_a_wander_is_drawn_from_its_seed_within_the_limits_and_rests_between_moves(arm):
    first = make_trajectory("wander", arm, motion_seed=3)
    assert first.duration == pytest.approx(1200 / 6.0, abs=15.0)
    t = np.linspace(0, first.duration, 20000)
    states = first.angles_at(t)
    assert arm.within_limits(states).all() and arm.nodes_from_angles(states)[:, 2:, 2].min() > 0.02
    b, l, r = np.degrees(states).T
    assert np.ptp(b) >= 100 and np.ptp(l) >= 60 and np.ptp(r) >= 50
    speed = np.degrees(np.abs(np.diff(states, axis=0)).max(axis=1)) / np.diff(t)
    assert speed.max() < 2.5 * 30.0 and (speed < 0.1).mean() > 0.1  # moves and rests
    again = make_trajectory("wander", arm, motion_seed=3)
    np.testing.assert_array_equal(again.knots, first.knots)
    other = make_trajectory("wander", arm, motion_seed=4)
    assert np.abs(other.angles_at(t[:500]) - states[:500]).max() > np.radians(5)
    faster = make_trajectory("wander", arm, motion_seed=3, speed=2.0)
    assert faster.duration == pytest.approx(first.duration / 2, rel=0.05)
    np.testing.assert_allclose(faster.angles_at(t[:500] / 2), states[:500], atol=1e-9)


def _digest(folder):
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(path.relative_to(folder).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_same_seed_same_files(tmp_path, arm):
    motion = make_trajectory("squares", arm, duration=20.0)
    for name in ("a", "b", "c"):
        simulate(tmp_path / name, motion, frames=2, seed=5 if name != "c" else 6,
                 cameras=default_rig()[:1])
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")


def test_the_d435s_wide_mode_sees_the_same_arm(tmp_path, arm):
    """848x480 with its own focal length: the same true pose, and the arm's mask as wide as the
    focal lengths say (the same arm, 424/384 as many pixels across)."""
    from o3dtrack.errors import RecordingError
    from o3dtrack.sim.simulate import simulate_run

    for size in ((640, 480), (848, 480)):
        simulate_run(tmp_path / f"{size[0]}", "hold", arm, frames=1, cameras=("left",),
                     noise="none", size=size)
    narrow, wide = (Recording(tmp_path / f"{w}" / "left") for w in (640, 848))
    assert (wide.width, wide.height) == (848, 480) and wide.K[0, 0] == pytest.approx(424.0)
    np.testing.assert_allclose(wide.cam2robot, narrow.cam2robot)
    spans = []
    for rec in (narrow, wide):
        cols = np.flatnonzero((rec.frame(0).mask == 255).any(axis=0))
        spans.append(cols.max() - cols.min())
    assert spans[1] / spans[0] == pytest.approx(424.0 / 384.0, rel=0.05)
    with pytest.raises(RecordingError, match="no D435 depth mode of 800x600"):
        simulate_run(tmp_path / "bad", "hold", arm, frames=1, cameras=("left",), size=(800, 600))
