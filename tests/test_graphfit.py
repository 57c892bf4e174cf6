import numpy as np
import pytest

from o3dtrack.cloud import arm_cloud
from o3dtrack.graphfit import GraphFitter, kmeans, moving_segments
from o3dtrack.io import Recording

from conftest import run_cli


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


def test_train_track_evaluate_chain(rig_runs, left_model, tmp_path):
    """The commands end to end on the short rig runs: a model directory, a SPEC CSV, metrics."""
    calib, model = left_model
    assert {p.name for p in model.iterdir()} == {"manifest.json", "correction.npz", "kalman.json"}
    run_cli("track", rig_runs / "test" / "left", "--calib", calib, "--model", model,
            "-o", tmp_path / "out.csv")
    rows = (tmp_path / "out.csv").read_text().splitlines()
    assert rows[0].startswith("frame,timestamp_s,alpha0_deg") and len(rows) == 13
    _, out, _ = run_cli("evaluate", tmp_path / "out.csv", "--truth", rig_runs / "test" / "left")
    err_alpha = float(out.split("err_alpha")[1].split()[0])
    # trained on a 40x-fast grid of 106 frames and tested on frames 10 s apart (smoothing has
    # little to work with): a working chain, not the accuracy the full runs measure
    assert err_alpha < 5.0
