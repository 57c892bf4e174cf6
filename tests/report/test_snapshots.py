"""Snapshots and plots: written, not blank, the arm drawn where it is."""

import numpy as np
import pytest

from o3dtrack.io.recording import Recording
from o3dtrack.report.snapshots import SKELETON_RGB, SnapshotRenderer
from o3dtrack.vision.cloud import arm_cloud


def _marker_pixel(renderer, point):
    """Where the fixed view draws a point: render a small blob there alone, take its centre
    (the pixels that differ from the view with nothing in it: the table's grid, the axes)."""
    blob = point + np.random.default_rng(0).normal(0, 0.002, (300, 3))
    image = renderer.render(blob).astype(int)
    empty = renderer.render(np.zeros((0, 3))).astype(int)
    v, u = np.nonzero(np.abs(image - empty).max(axis=2) > 60)
    return np.array([u.mean(), v.mean()])


def test_snapshot_shows_cloud_and_skeleton_where_the_arm_is(rig_runs, arm, tmp_path):
    rec = Recording(rig_runs / "test" / "left")
    frame = rec.frame(4)
    points = arm_cloud(frame, frame.mask == 255, rec.cam2robot)
    truth, _ = rec.state_at()
    skeleton = arm.key_points(np.radians(truth[4]))
    with SnapshotRenderer(640, 480) as renderer:
        image = renderer.render(points, skeleton, tmp_path / "snap.png")
        empty = renderer.render(np.zeros((0, 3)))
        wrist = _marker_pixel(renderer, skeleton[3])
        base = _marker_pixel(renderer, np.array([0.0, 0.0, 0.3]))  # far from this arm's wrist
    assert (tmp_path / "snap.png").stat().st_size > 5000
    red = (np.abs(image.astype(int) - np.array(SKELETON_RGB) * 255).max(axis=2) < 70)
    cloud = (np.abs(image.astype(int) - empty.astype(int)).max(axis=2) > 60) & ~red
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


def test_a_wrong_estimate_shows_as_warm_points_and_a_skeleton_apart_from_the_logs(rig_runs, arm):
    """The points coloured by their distance from the estimated arm: at the logged pose most are
    green; at a pose 10 degrees off in L most are not. The log's skeleton (blue) shows where the
    estimate's leaves it, and the caption names the error."""
    from o3dtrack.report.snapshots import (
        LOGGED_RGB,
        caption_lines,
        distance_colours,
        surface_distances,
    )

    rec = Recording(rig_runs / "test" / "left")
    frame = rec.frame(4)
    points = arm_cloud(frame, frame.mask == 255, rec.cam2robot)
    truth = np.radians(rec.state_at()[0][4])
    wrong = truth + np.radians([0.0, 10.0, 0.0])
    green = lambda q: np.mean(distance_colours(surface_distances(arm, points, q))[:, 1] > 0.6)  # noqa: E731
    assert green(truth) > 0.6 and green(wrong) < green(truth) - 0.25
    with SnapshotRenderer(640, 480) as renderer:
        images = {}
        for name, q in (("right", truth), ("wrong", wrong)):
            images[name] = renderer.render(
                points, arm.key_points(q), logged=arm.key_points(truth),
                distances=surface_distances(arm, points, q),
                caption=caption_lines(4, 0.4, q, "ok", np.degrees(q - truth)))
    blue = {k: (np.abs(im.astype(int) - np.array(LOGGED_RGB) * 255).max(axis=2) < 70).sum()
            for k, im in images.items()}
    assert blue["wrong"] > 100 and blue["right"] < blue["wrong"] / 4, blue
    assert caption_lines(4, 0.4, wrong, "ok", [0.0, 10.0, 0.0])[2] == \
        "vs log: B +0.0  L +10.0  R +0.0 deg"
    assert (images["wrong"][:60, :200].min(axis=2) < 100).any()  # the caption is written
