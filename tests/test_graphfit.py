import numpy as np
import pytest

from o3dtrack.cloud import arm_cloud
from o3dtrack.graphfit import GraphFitter, kmeans, moving_segments
from o3dtrack.io import Recording


def test_kmeans_finds_separated_clusters(rng):
    truth = rng.uniform(-1, 1, (6, 3))
    points = np.concatenate([c + rng.normal(0, 0.01, (200, 3)) for c in truth])
    start = truth + rng.normal(0, 0.2, truth.shape)
    found = kmeans(points, start, n_iter=20)
    np.testing.assert_allclose(np.sort(found, axis=0), np.sort(truth, axis=0), atol=0.01)


def test_effector_segments_end_at_the_tool(arm, rng):
    angles = np.radians([[60.0, 70.0, 20.0], [120.0, 40.0, 50.0]])
    seg = moving_segments(arm, angles)
    np.testing.assert_allclose(seg[:, -1, 1], arm.tool_from_angles(angles), atol=1e-12)
    np.testing.assert_allclose(seg[:, 2, 1, 2], seg[:, 2, 0, 2])  # forward from the wrist: level


@pytest.mark.parametrize("camera", ["left", "right"])
def test_graph_fit_recovers_the_angles(rig_runs, arm, camera):
    """Frames 10 s apart (each starts from the coarse search), ground-truth masks, true pose."""
    rec = Recording(rig_runs / "test" / camera)
    truth, _ = rec.state_at()
    fitter = GraphFitter(arm)
    errors = []
    for frame in rec:
        fitter.reset()
        fit = fitter.fit(fitter.link_points(arm_cloud(frame, frame.mask == 255, rec.cam2robot)))
        errors.append(np.degrees(fit.angles) - truth[frame.index])
    errors = np.abs(np.array(errors))
    # before any learnt correction: the links' visible side and the effector's shape bias it a
    # little; a wrong solution (mirror elbow, wrong heading) is off by tens of degrees
    assert np.median(errors) < 2.5
    assert np.percentile(errors, 90) < 8.0
