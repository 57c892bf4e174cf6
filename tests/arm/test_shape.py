"""The learned arm: link frames, the shape learned from a run, the graph fit and the calibration
refined against it, on an arm whose surface the trackers do not know (the detailed uArm)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from o3dtrack.arm.loader import load_arm
from o3dtrack.arm.model import LINKS
from o3dtrack.arm.shape import ArmShape
from o3dtrack.errors import ModelError, ShapeError
from o3dtrack.estimators.graphfit import GraphFitter, fit_run
from o3dtrack.io.recording import Recording
from o3dtrack.sim.scene import ArmSurface
from o3dtrack.sim.simulate import default_rig, make_trajectory, simulate
from o3dtrack.sim.variants import detailed_parts
from o3dtrack.tracking.models import GraphModel
from o3dtrack.vision.calibration import pose_error, workspace_error
from o3dtrack.vision.cloud import arm_cloud
from o3dtrack.vision.refine import refine_pose

# the detailed arm's runs and what is learned from them are made once, on one worker
pytestmark = pytest.mark.xdist_group("detailed_arm")

@pytest.fixture(scope="module")
def detailed(tmp_path_factory, arm):
    """The detailed uArm seen by the default rig's left camera: a fast grid (training) and the
    squares spread thin (test); clouds of the true mask in the true robot frame, with angles."""
    out = tmp_path_factory.mktemp("detailed")
    surface = ArmSurface(arm, detailed_parts(arm))
    camera = default_rig()[:1]
    grid = make_trajectory("grid", arm)
    simulate(out / "train", make_trajectory("grid", arm, duration=grid.duration / 14),
             cameras=camera, surface=surface, seed=4)
    simulate(out / "test", make_trajectory("squares", arm), frames=40, fps=2.0, cameras=camera,
             surface=surface, seed=5)

    def clouds(split):
        rec = Recording(out / split / "left")
        frames = [rec.frame(i) for i in range(len(rec))]
        points = [arm_cloud(f, f.mask == 255, rec.cam2robot) for f in frames]
        return rec, points, np.radians(rec.state_at()[0])
    return clouds("train"), clouds("test")


@pytest.fixture(scope="module")
def shape(detailed, arm):
    (rec, clouds, angles), _ = detailed
    fitter = GraphFitter(arm)
    return ArmShape.learn(arm, [fitter.link_points(c) for c in clouds], angles, rec.cam2robot[:3, 3])


def test_link_frames_follow_the_kinematics(arm, rng):
    angles = rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (20, 3))
    frames = arm.link_frames(angles)
    R = frames[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    key = arm.key_points(angles)
    np.testing.assert_allclose(frames[..., :3, 3], key[:, [0, 1, 2, 3]], atol=1e-12)
    # the lower arm and forearm point along their links, every frame's y is the joint axis
    np.testing.assert_allclose(frames[:, 1, :3, 0] * arm.lower_arm, key[:, 2] - key[:, 1], atol=1e-12)
    np.testing.assert_allclose(frames[:, 2, :3, 0] * arm.forearm, key[:, 3] - key[:, 2], atol=1e-12)
    for a in angles[:5]:
        frames, omega, offset = arm.link_motion(a)
        q = rng.normal(0, 0.05, 3)
        for k in range(len(LINKS)):
            p = frames[k, :3, :3] @ q + frames[k, :3, 3]
            for j in range(3):
                step = np.eye(3)[j] * 1e-6
                moved = arm.link_frames(a + step)[k]
                numeric = (moved[:3, :3] @ q + moved[:3, 3] - p) / 1e-6
                np.testing.assert_allclose(np.cross(omega[k, j], p) + offset[k, j], numeric,
                                           atol=1e-5)


def test_learned_shape_fits_the_arm_it_saw_and_no_other_pose(detailed, shape, arm):
    _, (_, clouds, angles) = detailed
    fitter = GraphFitter(arm)
    right, wrong = [], []
    for points, a in zip(clouds, angles):
        points = fitter.link_points(points)
        right.append(np.median(np.abs(shape.distance(points, a)[0])))
        # the links lifted: their points leave the surfaces (turning B mostly slides the points
        # along the links' tops, which is why the fit also scores the surface against the cloud)
        wrong.append(np.median(np.abs(shape.distance(points, a + np.radians([0.0, 3.0, 3.0]))[0])))
    # the surface noise the shape measured, and the points of unseen frames on it to ~1 mm
    assert 0 < shape.noise < 0.003
    assert np.median(right) < 0.0015
    assert np.median(wrong) > 1.5 * np.median(right)


def test_shape_jacobian_and_file(detailed, shape, arm, tmp_path):
    _, (_, clouds, angles) = detailed
    points, a = GraphFitter(arm).link_points(clouds[3])[:200], angles[3]
    d, link, jac = shape.distance(points, a, jacobian=True)
    numeric = np.stack([(shape.distance(points, a + e)[0] - shape.distance(points, a - e)[0]) / 2e-6
                        for e in np.eye(3) * 1e-6], axis=1)
    np.testing.assert_allclose(jac, numeric, atol=1e-4)
    shape.save(tmp_path / "shape.npz")
    loaded = ArmShape.load(tmp_path / "shape.npz", arm)
    np.testing.assert_allclose(loaded.distance(points, a)[0], d, atol=2e-4)  # stored as float16
    (tmp_path / "bad.npz").write_bytes(b"not a shape")
    with pytest.raises(ShapeError, match="unreadable shape file"):
        ArmShape.load(tmp_path / "bad.npz", arm)


def _distance_to_arm_mm(surface, points, angles):
    import open3d as o3d

    mesh = surface.moving(angles)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.triangles.astype(np.uint32))
    return scene.compute_distance(np.asarray(points, np.float32)).numpy() * 1000


def test_a_cloud_bent_with_its_learned_links_is_the_arm_at_the_bent_pose(detailed, shape, arm):
    """The CNN's bending augmentation: each point of a cloud carried with the link the learned
    shape gives it lands on the true (detailed) arm posed at the bent angles."""
    from o3dtrack.estimators.cnn.train import bend

    surface = ArmSurface(arm, detailed_parts(arm))
    _, (_, clouds, angles) = detailed
    for i in range(0, len(clouds), 8):
        a = angles[i]
        b = a + np.radians([0.0, 6.0, -6.0])
        if not arm.within_limits(b):
            b = a + np.radians([0.0, -6.0, 6.0])
        before = _distance_to_arm_mm(surface, clouds[i], a)
        links = shape.link_labels(clouds[i], a)
        assert np.mean(links >= 1) > 0.5  # most of the cloud is on the links that bend
        bent = _distance_to_arm_mm(surface, bend(clouds[i], links, arm, a, b), b)
        unbent = _distance_to_arm_mm(surface, clouds[i], b)
        # points move rigidly with their link, so only the wrongly labelled ones move off
        assert np.mean(bent > before + 2.0) < 0.05, i
        assert np.median(bent) < np.median(before) + 0.2
        assert np.mean(unbent > before + 2.0) > 0.2  # a 6 deg bend moves the arm that much


def test_too_little_arm_to_learn_is_refused(arm):
    with pytest.raises(ShapeError, match="needs a training run"):
        ArmShape.learn(arm, [np.zeros((5, 3))] * 30, np.zeros((30, 3)), np.ones(3))


def _raw_error_deg(model, clouds, angles):
    fits = fit_run(model.fitter(), clouds).angles
    return np.degrees(np.abs(fits - angles).mean())


@pytest.fixture(scope="module")
def graph_models(detailed, arm):
    """Graph models of the detailed arm's training run, on the learned shape and on the tubes,
    and their raw fits' mean error on the test run (degrees)."""
    (rec, clouds, angles), (_, test_clouds, test_angles) = detailed
    models = {shape: GraphModel(arm, shape=shape).fit(clouds, angles,
                                                      viewpoint=rec.cam2robot[:3, 3])
              for shape in ("learn", "tubes")}
    return models, {k: _raw_error_deg(m, test_clouds, test_angles) for k, m in models.items()}


@pytest.mark.slow
def test_graph_fit_with_the_learned_shape_beats_the_tubes(detailed, graph_models, arm):
    _, (_, test_clouds, test_angles) = detailed
    models, raw = graph_models
    # the learned shape errs about 0.65 deg here, the tubes about 2.2 deg (raw fits, with no
    # correction)
    assert raw["learn"] < 0.6 * raw["tubes"]
    assert raw["learn"] < 1.2
    # something hides the elbow (30 mm about it): the surface there faces the camera but has no
    # points, and its samples must not drag the arm toward what is seen (about 0.76 deg with the
    # learned saturation, 1.17 deg without, against 0.64 deg with the elbow in view)
    hidden = [p[np.linalg.norm(p - arm.key_points(a)[2], axis=1) > 0.03]
              for p, a in zip(test_clouds, test_angles)]
    learned = models["learn"]
    assert 0.005 < learned.seen_scale_ < 0.03
    occluded = {}
    for scale in (learned.seen_scale_, None):
        fitter = learned.fitter()
        fitter.seen_scale = scale
        fits = fit_run(fitter, hidden).angles
        occluded[scale] = np.degrees(np.abs(fits - test_angles).mean())
    assert occluded[learned.seen_scale_] < raw["learn"] + 0.4
    assert occluded[learned.seen_scale_] < 0.9 * occluded[None]


@pytest.mark.slow
def test_points_off_the_arm_do_not_drag_the_learned_fit(detailed, graph_models, arm, rng):
    _, (_, test_clouds, test_angles) = detailed
    models, raw = graph_models
    learned = models["learn"]
    # a shadow the mask let in: a patch of table under the tool, 4% of the cloud's points
    shadowed = []
    for p, a in zip(test_clouds, test_angles):
        n = int(0.04 * len(p))
        tool = arm.key_points(a)[-1]
        patch = np.column_stack([tool[0] + rng.uniform(-0.03, 0.03, n),
                                 tool[1] + rng.uniform(-0.03, 0.03, n), rng.uniform(0, 0.005, n)])
        shadowed.append(np.vstack([p, patch]))
    error = {}
    for scale in (learned.seen_scale_, None):
        fitter = learned.fitter()
        assert fitter.outlier_scale == learned.seen_scale_
        fitter.outlier_scale = scale
        fits = fit_run(fitter, shadowed).angles
        error[scale] = np.degrees(np.abs(fits - test_angles).mean())
    # about 0.55 deg with the saturated steps, 2.9 deg without, 0.49 deg with no shadow
    assert error[learned.seen_scale_] < raw["learn"] + 0.2
    assert error[learned.seen_scale_] < 0.8 * error[None]


@pytest.mark.slow
def test_a_urdf_arms_meshes_are_a_shape_and_where_learning_starts(detailed, graph_models, arm,
                                                                 tmp_path):
    pytest.importorskip("yourdfpy")
    from o3dtrack.arm.urdf import write_urdf

    (rec, clouds, angles), (_, test_clouds, test_angles) = detailed
    surface = ArmSurface(arm, detailed_parts(arm))
    cad = load_arm(write_urdf(tmp_path / "arm.urdf", arm, dict(zip(LINKS, surface.parts)),
                                   surface.base))
    raw = {}
    for shape in ("mesh", "learn"):
        model = GraphModel(cad, shape=shape).fit(clouds, angles, viewpoint=rec.cam2robot[:3, 3])
        raw[shape] = _raw_error_deg(model, test_clouds, test_angles)
    # the arm's own meshes, exact here, fit better than what one camera's run taught; learning
    # from them keeps some of that (about 0.28 deg on the meshes, 0.53 learned from the meshes,
    # 0.94 learned from the motion alone)
    learned = graph_models[1]["learn"]
    assert raw["mesh"] < 0.5 * learned
    assert raw["learn"] < 0.85 * learned
    with pytest.raises(ModelError, match="URDF"):
        GraphModel(arm, shape="mesh")


@pytest.mark.slow
def test_refinement_brings_a_wrong_camera_pose_back_to_the_truth(detailed, arm):
    (rec, clouds, angles), _ = detailed
    fitter = GraphFitter(arm)
    # a turn about the base axis with a shift and a tilt: the error a tube fit of the holds
    # leaves on an arm that is not tubes, and the kind a learned shape absorbs when held fixed
    error = np.eye(4)
    error[:3, :3] = Rotation.from_euler("zy", [1.5, 0.5], degrees=True).as_matrix()
    error[:3, 3] = [0.003, -0.002, 0.0]
    truth = rec.cam2robot
    wrong = error @ truth
    moved = [fitter.link_points(p @ error[:3, :3].T + error[:3, 3]) for p in clouds]
    result = refine_pose(arm, moved, angles, wrong[:3, 3], frames=150)
    refined = result.correction @ wrong
    before, after = workspace_error(wrong, truth, arm), workspace_error(refined, truth, arm)
    # about 5.1 mm -> 1.4 mm mean over the working space
    assert after < 0.3 * before
    assert pose_error(refined, truth)[0] < 0.3  # about 1.58 -> 0.16 deg
    assert result.history and result.residual < 0.003


def test_the_fits_residuals_have_the_jacobian_they_report(detailed, shape, arm):
    """Every term of the learned-shape fit (graph points to centres, points to the surface,
    surface samples to the cloud) against central differences, away from the partner changes
    where a distance has a kink."""
    _, (_, clouds, angles) = detailed
    fitter = GraphFitter(arm, shape=shape, viewpoint=np.array([0.8, 0.5, 0.45]),
                         seen_scale=0.01)
    points = fitter.link_points(clouds[5])
    fitter.set_points(points)
    centres = fitter.reduce(points)
    start = angles[5] + np.radians([1.0, -0.5, 0.7])
    fitter._fit_link = shape.nearest_link(fitter._fit_cloud, arm.link_frames(start))
    r, jac = fitter._evaluate(start, centres)
    h = 1e-7
    numeric = np.stack([(fitter._evaluate(start + e, centres)[0]
                         - fitter._evaluate(start - e, centres)[0]) / (2 * h)
                        for e in np.eye(3) * h], axis=1)
    smooth = (np.abs(numeric - jac) < 1e-3).all(axis=1)  # a few partners switch within ±h
    assert smooth.mean() > 0.97
    np.testing.assert_allclose(jac[smooth], numeric[smooth], atol=1e-4)
    assert np.abs(jac).max() > 0.01  # not all zero


def test_nearest_link_is_the_link_whose_surface_is_nearest(shape, arm, rng):
    """The compiled choice of each point's link against each link's learned distance in NumPy,
    for points about the posed arm."""
    for angles in rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (5, 3)):
        frames = arm.link_frames(angles)
        points = arm.key_points(angles)[rng.integers(1, 6, 400)] + rng.normal(0, 0.03, (400, 3))
        R, o = frames[:, :3, :3], frames[:, :3, 3]
        local = np.einsum("kji,knj->kni", R, points[None] - o[:, None])
        want = np.abs(shape.local_distance(local)).argmin(axis=0)
        got = shape.nearest_link(points, frames)
        np.testing.assert_array_equal(got, want)
        assert len(np.unique(got)) >= 3


def _with_stray_points(clouds):
    """The clouds with a tenth more points scattered about 1 cm beside the arm, as a subtractor's
    mask leaves at the arm's edges."""
    rng = np.random.default_rng(0)
    return [np.concatenate([c, c[rng.choice(len(c), len(c) // 10)]
                            + rng.normal(0, 0.01, (len(c) // 10, 3))]) for c in clouds]


def _counted_fit_run(model, clouds):
    """A fresh fitter's raw fits of ``clouds`` (``fit_run``) and the residual evaluations spent,
    the solve's own rules alone: without the last steps with outliers saturated, which the stray
    points set off in most frames, each a few more evaluations under rules of its own."""
    fitter = model.fitter()
    fitter.outlier_scale = None
    count = [0]
    evaluate = fitter._evaluate

    def counted(angles, centres):
        count[0] += 1
        return evaluate(angles, centres)

    fitter._evaluate = counted
    return fit_run(fitter, clouds).angles, count[0]


@pytest.mark.slow
def test_a_rejected_step_is_retried_shorter_so_the_fit_spends_fewer_evaluations(detailed,
                                                                               graph_models,
                                                                               monkeypatch):
    """A step that raised the cost, retried at ten times the tiny damping that good steps leave,
    is nearly the same step again, for up to a dozen evaluations. Retried at least at a damping of
    the normal matrix's own diagonal (about half the step), the fits end at the same poses in
    fewer evaluations."""
    from o3dtrack.estimators import graphfit

    _, (_, test_clouds, test_angles) = detailed
    # stray points make the fit's nearest partners jump from step to step, and steps overshoot
    test_clouds = _with_stray_points(test_clouds)
    model = graph_models[0]["learn"]
    fits, evaluations = {}, {}
    retry = graphfit.REJECTED_DAMPING
    # the rule alone: a longer trial's fallback to the plain step avoids some of the same
    # rejections, which would hide part of what the retry's least damping saves
    monkeypatch.setattr(graphfit, "STEP_GROWTH", 1.0)
    for damping in (retry, 0.0):
        monkeypatch.setattr(graphfit, "REJECTED_DAMPING", damping)
        fits[damping], evaluations[damping] = _counted_fit_run(model, test_clouds)
    # about 439 evaluations against 473 here, the same poses in every frame
    assert evaluations[retry] < 0.97 * evaluations[0.0]
    error = {k: np.degrees(np.abs(v - test_angles).mean()) for k, v in fits.items()}
    assert error[retry] < error[0.0] + 0.05
    new, old = fits[retry], fits[0.0]
    # the same minimum, frame by frame, in most frames
    assert np.median(np.degrees(np.abs(new - old)).max(axis=1)) < 0.05


@pytest.mark.slow
def test_a_step_along_the_last_is_tried_longer_so_the_fit_spends_fewer_evaluations(
        detailed, graph_models, monkeypatch):
    """On the learned surface the accepted steps run down a valley, each much like the one
    before and shorter than the way left. Trying the next step twice as long, after two that
    agree, reaches the minimum in fewer evaluations, and no farther from the truth."""
    from o3dtrack.estimators import graphfit

    _, (_, test_clouds, test_angles) = detailed
    test_clouds = _with_stray_points(test_clouds)
    model = graph_models[0]["learn"]
    fits, evaluations = {}, {}
    growth = graphfit.STEP_GROWTH
    assert growth > 1.0
    for factor in (growth, 1.0):
        monkeypatch.setattr(graphfit, "STEP_GROWTH", factor)
        fits[factor], evaluations[factor] = _counted_fit_run(model, test_clouds)
    # about 441 evaluations against 454, 0.68 deg against 0.84 deg
    assert evaluations[growth] < 0.985 * evaluations[1.0]
    error = {k: np.degrees(np.abs(v - test_angles).mean()) for k, v in fits.items()}
    assert error[growth] < error[1.0] + 0.02
