import numpy as np
import pytest

from o3dtrack.estimators.graphfit import GraphFitter, kmeans, moving_segments
from o3dtrack.io.recording import Recording
from o3dtrack.vision.cloud import arm_cloud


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


def test_a_link_the_cloud_hides_from_the_camera_is_not_taken_for_missing(arm, left_model):
    """The learned arm posed, its lower arm in the cloud, its forearm and effector not: once
    with nothing before them (the arm is not where the pose says), once behind a plate of points
    nearer the camera (a hand before them). Only the first counts against the pose."""
    from o3dtrack.arm.model import LINKS
    from o3dtrack.tracking.models import GraphModel

    model = GraphModel.load(left_model[1], arm)
    angles = np.radians([90.0, 60.0, 40.0])
    surface, link = model.shape_.posed_surface(angles)
    lower = surface[link == LINKS.index("lower")]
    hidden = surface[(link == LINKS.index("fore")) | (link == LINKS.index("effector"))]
    camera = np.array([0.15, -0.9, 0.35])
    # the plate: across the lines of sight to the hidden links, halfway to them, 3 mm pitch
    centre = hidden.mean(axis=0)
    sight = (centre - camera) / np.linalg.norm(centre - camera)
    across = np.cross(sight, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    up = np.cross(across, sight)
    steps = np.arange(-0.06, 0.0601, 0.003)
    plate = (camera + 0.5 * (centre - camera) + steps[:, None, None] * across
             + steps[None, :, None] * up).reshape(-1, 3)
    fitter = model.fitter(viewpoint=camera)
    graph = fitter.graph_points(angles)
    behind = np.linalg.norm(graph - centre, axis=1) < 0.06

    def graph_terms(points):
        fitter.reset()
        fitter.set_points(points)
        centres = fitter.reduce(points)
        fitter._fit_link = fitter.shape.nearest_link(fitter._fit_cloud,
                                                     fitter._link_frames(angles))
        residuals, _ = fitter._evaluate(angles, centres)
        return residuals[:len(graph)], fitter.surface_gap(angles)

    plain, plain_gap = graph_terms(lower)
    shaded, shaded_gap = graph_terms(np.concatenate([lower, plate]))
    assert behind.sum() >= 5 and (plain[behind] > 0).sum() >= 3  # missing: counted
    assert not shaded[behind].any()  # hidden: not counted
    assert shaded_gap < 0.5 * plain_gap


def test_a_graph_model_fits_with_the_surface_samples_it_was_trained_with(arm, left_model,
                                                                         tmp_path):
    """The count of surface samples is part of a model (its correction learned the fits they
    give); a manifest without the count is of format 0, whose models were trained with 64 a
    link, and is tracked with 64. The surface's gap to the cloud, a median, takes at most 64 a
    link whatever the count."""
    import json
    import shutil

    from o3dtrack.estimators.graphfit import GAP_SAMPLES, SURFACE_SAMPLES
    from o3dtrack.tracking.models import FORMAT0_SURFACE_SAMPLES, GraphModel

    def saved_with(count):
        path = tmp_path / str(count)
        shutil.copytree(left_model[1], path)
        manifest = json.loads((path / "manifest.json").read_text())
        if count is None:
            del manifest["config"]["surface_samples"]
        else:
            manifest["config"]["surface_samples"] = count
        (path / "manifest.json").write_text(json.dumps(manifest))
        return GraphModel.load(path, arm).fitter()

    trained = GraphModel.load(left_model[1], arm)
    assert trained.surface_samples == SURFACE_SAMPLES
    sizes = np.array([len(s) for s in trained.shape_.surfaces])
    assert np.median(sizes) > 3 * GAP_SAMPLES  # the counts below differ on most links

    def per_link(samples):
        return np.bincount(samples[2], minlength=len(sizes))

    for count, expected in ((3 * GAP_SAMPLES, 3 * GAP_SAMPLES), (None, FORMAT0_SURFACE_SAMPLES),
                            (GAP_SAMPLES // 2, GAP_SAMPLES // 2)):
        fitter = saved_with(count)
        np.testing.assert_array_equal(per_link(fitter._samples), np.minimum(sizes, expected))
        np.testing.assert_array_equal(per_link(fitter._gap_samples),
                                      np.minimum(sizes, min(expected, GAP_SAMPLES)))
