import numpy as np
import open3d as o3d
import pytest

from o3dtrack.sim.camera import (
    D435_BASELINE,
    D435_FX,
    D435_SUBPIXEL,
    DepthCamera,
    NoiseModel,
    depth_image,
    look_at,
)


def plane_scene(point, normal, size=20.0):
    """A large square plane through ``point`` with ``normal`` (robot frame, metres)."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    corners = np.asarray(point) + size * np.array([-a - b, a - b, a + b, -a + b])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(corners.astype(np.float32)),
                        o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32)))
    return scene


def test_plane_depth_matches_analytic_distance():
    cam2robot = look_at((0.8, -0.4, 0.6), (0.0, 0.1, 0.0))
    camera = DepthCamera("test", cam2robot)
    normal, point = np.array([0.1, 0.2, 1.0]), np.array([0.0, 0.0, 0.02])
    depth, _, _ = camera.cast(plane_scene(point, normal))
    # analytic: in camera coordinates the plane is n_c . X = d_c, and X = Z * (x, y, 1)
    R, c = cam2robot[:3, :3], cam2robot[:3, 3]
    n = normal / np.linalg.norm(normal)
    n_c, d_c = R.T @ n, n @ (point - c)
    expected = d_c / (camera.directions_cam @ n_c)
    seen = np.isfinite(depth)
    assert seen.mean() > 0.5
    np.testing.assert_allclose(depth[seen], expected[seen], rtol=2e-6, atol=2e-6)
    # and the 1 mm quantisation keeps it to half a millimetre (plus float32 ray precision)
    z = camera.noisy_depth(depth, np.ones_like(depth), NoiseModel.none(), np.random.default_rng(0))
    err = depth_image(z)[seen] / 1000.0 - expected[seen]
    assert np.all(np.abs(err) <= 0.5e-3 + 4e-6 * expected[seen])


@pytest.mark.parametrize("distance", [0.5, 1.0])
def test_noise_rms_follows_z_squared(distance):
    camera = DepthCamera("test", look_at((0.0, 0.0, distance), (0.0, 0.0, 0.0), up=(0, 1, 0)))
    depth, normals, _ = camera.cast(plane_scene((0, 0, 0), (0, 0, 1)))
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(4):
        z = depth_image(camera.noisy_depth(depth, camera.incidence_cos(normals), NoiseModel(), rng))
        ok = z > 0
        errors.append(z[ok] / 1000.0 - depth[ok])
    errors = np.concatenate(errors)
    quantisation = 1e-3 / np.sqrt(12)  # the 1 mm step adds its own variance
    rms = np.sqrt(np.mean(errors ** 2) - quantisation ** 2)
    expected = distance ** 2 * D435_SUBPIXEL / (D435_FX * D435_BASELINE)
    assert rms == pytest.approx(expected, rel=0.15)


def test_invalid_band_on_the_left_and_minimum_range():
    distance = 1.0
    camera = DepthCamera("test", look_at((0.0, 0.0, distance), (0.0, 0.0, 0.0), up=(0, 1, 0)))
    depth, normals, _ = camera.cast(plane_scene((0, 0, 0), (0, 0, 1)))
    z = camera.noisy_depth(depth, camera.incidence_cos(normals), NoiseModel(), np.random.default_rng(1))
    band = D435_BASELINE * D435_FX / distance  # about 19 px at 1 m
    invalid_per_column = (z == 0).mean(axis=0)
    assert invalid_per_column[: int(band) - 1].min() == 1.0
    assert invalid_per_column[int(band) + 2:].max() < 0.05
    near = DepthCamera("near", look_at((0.0, 0.0, 0.1), (0.0, 0.0, 0.0), up=(0, 1, 0)))
    depth, normals, _ = near.cast(plane_scene((0, 0, 0), (0, 0, 1)))
    z = near.noisy_depth(depth, near.incidence_cos(normals), NoiseModel(), np.random.default_rng(1))
    assert (z == 0).all()  # 0.1 m is inside the minimum range f * B / 126 = 0.15 m


def test_shadow_beside_a_near_object_and_edge_artefacts():
    camera = DepthCamera("test", look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), up=(0, 1, 0)))
    scene = plane_scene((0, 0, 0), (0, 0, 1))
    box = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.5).translate((-0.05, -0.05, 0.0))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    depth, normals, _ = camera.cast(scene)
    z = camera.noisy_depth(depth, camera.incidence_cos(normals), NoiseModel(), np.random.default_rng(2))
    row = camera.height // 2
    top = np.flatnonzero(depth[row] < 0.6)  # the box top, 0.5 m from the camera
    left_edge = top[0]
    shadow = D435_FX * D435_BASELINE * (1 / 0.5 - 1 / 1.0)  # about 19 px
    rows = slice(row - 5, row + 5)
    assert (z[rows, left_edge - int(shadow) + 2: left_edge - 1] == 0).all()
    assert (z[rows, top[-1] + 3: top[-1] + 20] > 0).mean() > 0.9  # no shadow on the right side
    clean = NoiseModel.none()
    assert (camera.noisy_depth(depth, np.ones_like(depth), clean, None)[rows, left_edge - 10] > 0).all()
