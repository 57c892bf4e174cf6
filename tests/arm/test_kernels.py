"""The fit's compiled inner loops against what they compute: the kinematics, nearest points, and
the robust least-squares minimum."""

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from o3dtrack.arm import kernels
from o3dtrack.arm.model import distance_to_segments
from o3dtrack.estimators.graphfit import SEGMENT_ENDS, robust_least_squares


def test_arm_motion_is_the_arm_models_kinematics(arm, rng):
    dims = kernels.arm_dimensions(arm)
    for angles in rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (20, 3)):
        key, dkey = arm.key_points(angles, jacobian=True)
        frames, omega, offset = arm.link_motion(angles, key)
        for want, got in zip((key, dkey, frames, omega, offset), kernels.arm_motion(angles, dims)):
            np.testing.assert_allclose(got, want, atol=1e-12)


def test_cell_grid_finds_the_nearest_point_within_its_reach(rng):
    shell = rng.normal(size=(1500, 3))
    shell *= 0.1 / np.linalg.norm(shell, axis=1, keepdims=True)  # a surface, as a cloud is
    for spread in ([0.2, 0.05, 0.1], [0.01, 0.01, 0.01], [2.0, 0.1, 0.1], None):  # 3rd: 64 cells
        points = shell if spread is None else rng.normal(size=(1500, 3)) * spread
        queries = rng.normal(size=(300, 3)) * 0.15
        truth, index = cKDTree(points).query(queries)
        grid = kernels.CellGrid(points, 0.015)
        distance, partner = grid.nearest(queries)
        np.testing.assert_allclose(distance, truth, atol=1e-12)
        np.testing.assert_allclose(partner, points[index], atol=1e-12)
        distance, partner = grid.nearest(queries, 0.03)
        near = truth <= 0.03
        np.testing.assert_allclose(distance[near], truth[near], atol=1e-12)
        assert np.all(distance[~near] == 0.03)
        np.testing.assert_array_equal(partner[~near], queries[~near])


def test_coarse_best_are_the_grid_states_nearest_the_centres(arm, rng):
    """The compiled, pruned coarse search picks the same states, in the same order, as scoring
    every state of the grid in NumPy; and centres taken from a grid state's own links find it."""
    states = rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (400, 3))
    states = states[arm.within_limits(states)]
    segments = np.ascontiguousarray(arm.key_points(states)[:, SEGMENT_ENDS])
    for truth, radii in ((7, np.zeros(segments.shape[1])),
                         (123, rng.uniform(0.005, 0.03, segments.shape[1]))):
        a, b = segments[truth, :, 0], segments[truth, :, 1]
        t = rng.uniform(0, 1, (40, 1))
        link = rng.integers(0, len(a), 40)
        centres = a[link] + t * (b[link] - a[link]) + rng.normal(0, 0.002, (40, 3))
        dist, which, _ = distance_to_segments(centres, segments)
        cost = np.minimum(np.abs(dist - radii[which]), 0.05).mean(axis=1)
        want = np.argsort(cost, kind="stable")[:3]
        got = kernels.coarse_best(centres, segments, radii, 0.05, 3)
        np.testing.assert_array_equal(got, want)
        if not radii.any():  # centres on a state's own pin lines
            assert got[0] == truth


def test_robust_least_squares_reaches_scipys_soft_l1_minimum(rng):
    """A plane z = a x + b y + c through points with a fifth of gross outliers: the same minimum
    as SciPy's soft-L1 solver, and far nearer the true plane than plain least squares."""
    truth = np.array([0.3, -0.2, 0.05])
    xy = rng.uniform(-0.2, 0.2, (400, 2))
    z = xy @ truth[:2] + truth[2] + rng.normal(0, 0.002, 400)
    z[::5] += rng.uniform(0.02, 0.1, 80)
    design = np.column_stack([xy, np.ones(len(xy))])

    def evaluate(p):
        return design @ p - z, design

    bounds = (np.full(3, -1.0), np.full(3, 1.0))
    ours = robust_least_squares(evaluate, np.zeros(3), bounds, 0.004, 100, xtol=1e-10, ftol=1e-12)
    scipy = least_squares(lambda p: evaluate(p)[0], np.zeros(3), jac=lambda p: design,
                          bounds=bounds, loss="soft_l1", f_scale=0.004, xtol=1e-12, ftol=1e-12)
    np.testing.assert_allclose(ours.x, scipy.x, atol=1e-6)
    np.testing.assert_allclose(ours.cost, scipy.cost, rtol=1e-6)
    plain = np.linalg.lstsq(design, z, rcond=None)[0]
    assert np.abs(ours.x - truth).max() < 0.3 * np.abs(plain - truth).max()


def test_nearest_segment_is_the_batched_distance_and_the_closest_sample(rng):
    """One state's compiled path against the NumPy path of a batch of one, and against points
    sampled densely along the segments."""
    for n, s in ((500, 4), (50, 1), (1, 7)):
        points = rng.normal(size=(n, 3)) * 0.1
        segments = rng.normal(size=(s, 2, 3)) * 0.1
        got = distance_to_segments(points, segments)
        want = [x[0] for x in distance_to_segments(points, segments[None])]
        np.testing.assert_allclose(got[0], want[0], atol=1e-15)
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_allclose(got[2], want[2], atol=1e-12)
        t = np.linspace(0, 1, 2001)
        dense = (segments[:, None, 0] + t[:, None] * (segments[:, None, 1] - segments[:, None, 0]))
        sampled = cKDTree(dense.reshape(-1, 3)).query(points)[0]
        assert np.all(got[0] <= sampled + 1e-12) and np.all(got[0] > sampled - 2e-4)


def test_ray_columns_picks_the_column_under_where_the_ray_meets_the_surface(rng):
    """Columns on the plane z = 0 (normals +z) every 2 mm; each point is a surface point moved
    along a slanted ray by depth noise. The column found is the one nearest the hit, not the
    one nearest the noisy point, after the second pass started from the first pass's hit."""
    grid = np.arange(-0.05, 0.0501, 0.002)
    centre = np.stack(np.meshgrid(grid, grid, [0.0], indexing="ij"), -1).reshape(-1, 3)
    normal = np.tile([0.0, 0.0, 1.0], (len(centre), 1))
    tree = cKDTree(centre)
    hit = np.column_stack([rng.uniform(-0.04, 0.04, (300, 2)), np.zeros(300)])
    ray = rng.normal(size=(300, 3)) * [0.5, 0.5, 0.0] + [0, 0, 1.0]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)  # towards the camera, > 0.3 to the normal
    points = hit + rng.uniform(-0.008, 0.008, (300, 1)) * ray
    near = points
    for _ in range(2):
        dist, idx = tree.query(near, k=16, distance_upper_bound=0.014)
        column, lateral, near = kernels.ray_columns(points, ray, centre, normal, idx,
                                                    np.isfinite(dist), 0.3, 0.01)
    np.testing.assert_array_equal(column, tree.query(hit)[1])
    np.testing.assert_allclose(near, hit, atol=1e-12)
    np.testing.assert_allclose(lateral, np.sum((hit - centre[column]) ** 2, axis=1), atol=1e-15)
    # a ray along the surface meets no column
    _, lateral, near = kernels.ray_columns(points[:1], np.array([[1.0, 0, 0]]), centre, normal,
                                           idx[:1], np.isfinite(dist[:1]), 0.3, 0.01)
    assert np.isinf(lateral[0]) and np.array_equal(near, points[:1])


def test_spacing_is_the_median_gap_to_the_nearest_other_point(rng):
    step = 0.004
    grid = np.stack(np.meshgrid(np.arange(20) * step, np.arange(15) * step, [0.5]), -1)
    points = grid.reshape(-1, 3) + rng.normal(scale=step / 50, size=(300, 3))
    assert abs(kernels.spacing(points) - step) < step / 10
    truth = cKDTree(points).query(points, k=2)[0][:, 1]
    assert abs(kernels.spacing(points, 1) - np.median(truth)) < 1e-9
    assert abs(kernels.spacing(points) - np.median(truth[::5])) < 1e-9


def test_hidden_is_behind_the_cloud_along_every_line_of_sight(rng):
    """A patch of cloud 0.5 m in front of the camera hides what lies behind it, not what lies
    beside or in front of it, nor what a second camera sees past it."""
    step = 0.004
    wall = np.stack(np.meshgrid(np.arange(-10, 11) * step, np.arange(-10, 11) * step, [0.5]),
                    -1).reshape(-1, 3)
    camera = np.zeros((1, 3))
    behind = np.array([[0.0, 0.0, 0.6], [0.02, -0.01, 0.8]])
    beside = np.array([[0.1, 0.0, 0.6], [0.0, 0.06, 0.6]])  # outside the patch's shadow
    front = np.array([[0.0, 0.0, 0.45], [0.0, 0.0, 0.5 + step / 2]])  # or on the patch
    got = kernels.hidden(np.concatenate([behind, beside, front]), wall, camera, step)
    np.testing.assert_array_equal(got, [True, True, False, False, False, False])
    # a second camera off to the side sees the first point past the patch's edge
    cameras = np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.6]])
    np.testing.assert_array_equal(kernels.hidden(behind[:1], wall, cameras, step), [False])
