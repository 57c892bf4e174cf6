"""Snapshots and plots: written, not blank, the arm drawn where it is."""

import numpy as np
import pytest

from o3dtrack.io.recording import Recording
from o3dtrack.report.snapshots import SKELETON_RGB, SnapshotRenderer
from o3dtrack.vision.cloud import arm_cloud


def _marker_pixel(renderer, point):
    """Where the fixed view draws a point: render a small blob there alone, take its centre."""
    blob = point + np.random.default_rng(0).normal(0, 0.002, (300, 3))
    image = renderer.render(blob)
    v, u = np.nonzero(image.min(axis=2) < 200)
    return np.array([u.mean(), v.mean()])


def test_snapshot_shows_cloud_and_skeleton_where_the_arm_is(rig_runs, arm, tmp_path):
    rec = Recording(rig_runs / "test" / "left")
    frame = rec.frame(4)
    points = arm_cloud(frame, frame.mask == 255, rec.cam2robot)
    truth, _ = rec.state_at()
    skeleton = arm.key_points(np.radians(truth[4]))
    with SnapshotRenderer(640, 480) as renderer:
        image = renderer.render(points, skeleton, tmp_path / "snap.png")
        wrist = _marker_pixel(renderer, skeleton[3])
        base = _marker_pixel(renderer, np.array([0.0, 0.0, 0.3]))  # far from this arm's wrist
    assert (tmp_path / "snap.png").stat().st_size > 5000
    red = (np.abs(image.astype(int) - np.array(SKELETON_RGB) * 255).max(axis=2) < 70)
    cloud = (image.min(axis=2) < 200) & ~red
    assert red.sum() > 300 and cloud.sum() > 2000  # not blank: both are drawn
    v, u = np.nonzero(red)
    near = lambda p, mask, r: mask[int(p[1]) - r:int(p[1]) + r, int(p[0]) - r:int(p[0]) + r].any()  # noqa: E731
    assert near(wrist, red, 8) and near(wrist, cloud, 12)  # skeleton and cloud at the true wrist
    assert np.linalg.norm(wrist - base) > 30 and not near(base, red, 8)


def test_plots_are_written(tmp_path, rng):
    pytest.importorskip("matplotlib")
    from o3dtrack.report.plots import plot_run

    t = np.arange(100) / 6
    truth = np.stack([90 + 20 * np.sin(t / 3), 60 + 5 * t / 16, 30 + 0 * t], axis=1)
    est = truth + rng.normal(0, 0.5, truth.shape)
    tool = rng.normal(0, 50, (100, 3))
    paths = plot_run(tmp_path, t, est, tool, truth, tool + 1.0, title="test")
    import cv2

    assert [p.name for p in paths] == ["angles.png", "positions.png", "tool_3d.png"]
    for p in paths:
        image = cv2.imread(str(p))
        assert image is not None and image.shape[0] > 300 and image.std() > 10
