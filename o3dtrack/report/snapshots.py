"""Headless snapshots (like the paper's Fig. 4d): the arm cloud in the robot frame with the fitted
skeleton drawn over it, rendered by Open3D's Visualizer into a hidden window (Mesa EGL, no display).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

#: A three-quarter view of the working space from the front left, above the table.
DEFAULT_VIEW = {"lookat": [0.12, 0.0, 0.12], "front": [0.75, -0.45, 0.48], "up": [0.0, 0.0, 1.0],
                "zoom": 0.4}
SKELETON_RGB = (0.86, 0.08, 0.08)
SURFACE_RGB = (1.0, 0.6, 0.1)


def private_runtime_dir():
    """Give the renderer a valid ``XDG_RUNTIME_DIR`` where the environment has none.

    Opening the hidden window, Mesa's EGL asks libwayland for a compositor, and libwayland
    prints ``error: XDG_RUNTIME_DIR is invalid or not set`` on stderr where the variable is not
    an absolute path, as under cron, ssh without a login session or a container. A folder of
    this user's own (absolute, mode 0700, as the XDG base directory spec has it) keeps that line
    off a run that went well; no compositor is found in it, and EGL renders headless as before.
    A valid folder the environment already names is left as it is.

    Returns
    -------
    str
        The folder ``XDG_RUNTIME_DIR`` names now.
    """
    current = os.environ.get("XDG_RUNTIME_DIR", "")
    if not hasattr(os, "getuid"):  # Windows: no EGL, no libwayland
        return current
    try:
        info = os.stat(current) if os.path.isabs(current) else None
    except OSError:
        info = None
    if info is not None and stat.S_ISDIR(info.st_mode) and info.st_uid == os.getuid() and \
            not info.st_mode & 0o077:
        return current
    import atexit
    import shutil
    import tempfile

    folder = tempfile.mkdtemp(prefix="o3dtrack-runtime-")  # mode 0700
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    os.environ["XDG_RUNTIME_DIR"] = folder
    return folder


class SnapshotRenderer:
    """Renders clouds and skeletons to PNG; one hidden window, reused frame after frame.

    Parameters
    ----------
    width, height : int, pixels
    view : dict
        ``lookat``, ``front``, ``up`` (robot frame) and ``zoom`` of Open3D's ViewControl.
    """

    def __init__(self, width=800, height=600, view=None):
        private_runtime_dir()  # before EGL starts (see there)
        import open3d as o3d

        self._o3d = o3d
        # the window's GLFW/EGL notices go to stdout, where `track --json-lines` writes its rows
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        self.width, self.height = width, height
        self.view = {**DEFAULT_VIEW, **(view or {})}
        self._vis = o3d.visualization.Visualizer()
        if not self._vis.create_window(visible=False, width=width, height=height):
            raise RuntimeError("Open3D could not open a hidden window (EGL/Mesa missing?)")
        options = self._vis.get_render_option()
        options.point_size = 2.0
        options.background_color = np.array([1.0, 1.0, 1.0])

    def _meshes(self, skeleton, radius):
        o3d = self._o3d
        meshes = []
        for p in skeleton:
            sphere = o3d.geometry.TriangleMesh.create_sphere(radius * 1.8, resolution=10)
            meshes.append(sphere.translate(p))
        for a, b in zip(skeleton[:-1], skeleton[1:]):
            length = float(np.linalg.norm(b - a))
            if length < 1e-6:
                continue
            tube = o3d.geometry.TriangleMesh.create_cylinder(radius, length, resolution=12)
            z = (b - a) / length
            axis = np.cross([0.0, 0.0, 1.0], z)
            angle = np.arccos(np.clip(z[2], -1, 1))
            if np.linalg.norm(axis) > 1e-9:
                tube.rotate(o3d.geometry.get_rotation_matrix_from_axis_angle(
                    axis / np.linalg.norm(axis) * angle), center=(0, 0, 0))
            elif z[2] < 0:
                tube.rotate(np.diag([1.0, -1.0, -1.0]), center=(0, 0, 0))
            meshes.append(tube.translate((a + b) / 2))
        mesh = meshes[0]
        for m in meshes[1:]:
            mesh += m
        mesh.compute_vertex_normals()
        mesh.paint_uniform_color(SKELETON_RGB)
        return mesh

    def _draw(self, geometries):
        """Render geometries in the fixed view; (height, width, 3) uint8."""
        o3d = self._o3d
        vis = self._vis
        vis.clear_geometries()
        # the working space's corners fix the framing, whatever the frame holds
        frame = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            np.array([[-0.3, -0.35, 0.0], [0.45, 0.35, 0.0], [0.0, 0.0, 0.45]])))
        frame.paint_uniform_color([1.0, 1.0, 1.0])
        vis.add_geometry(frame, reset_bounding_box=True)
        for g in geometries:
            vis.add_geometry(g, reset_bounding_box=False)
        control = vis.get_view_control()
        control.set_lookat(self.view["lookat"])
        control.set_front(self.view["front"])
        control.set_up(self.view["up"])
        control.set_zoom(self.view["zoom"])
        vis.poll_events()
        vis.update_renderer()
        return (np.asarray(vis.capture_screen_float_buffer(do_render=True)) * 255).astype(np.uint8)

    def render(self, points, skeleton=None, path=None, *, radius=0.004, surface=None):
        """Render one frame: the cloud, then the skeleton drawn over it (never hidden by points).

        Parameters
        ----------
        points : ndarray, shape (n, 3), metres, robot frame
        skeleton : ndarray, shape (k, 3), optional
            Joint positions drawn as a chain of red tubes (``ArmModel.key_points``).
        surface : ndarray, shape (m, 3), optional
            A learned arm surface posed at the estimate (``ArmShape.posed_surface``), drawn in
            orange among the cloud's points.
        path : str or Path, optional
            PNG to write.

        Returns
        -------
        ndarray, shape (height, width, 3), uint8
        """
        o3d = self._o3d
        points = np.asarray(points, float).reshape(-1, 3)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if len(points):
            z = points[:, 2]
            shade = np.clip((z - z.min()) / max(np.ptp(z), 1e-6), 0, 1)[:, None]
            cloud.colors = o3d.utility.Vector3dVector(0.15 + 0.45 * shade * np.array([[0.3, 0.6, 1.0]]))
        geometries = [cloud]
        if surface is not None and len(surface):
            learned = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(surface, float)))
            learned.paint_uniform_color(SURFACE_RGB)
            geometries.append(learned)
        image = self._draw(geometries)
        if skeleton is not None and len(skeleton) > 1:
            drawn = self._draw([self._meshes(np.asarray(skeleton, float), radius)])
            over = drawn.min(axis=2) < 250
            image[over] = drawn[over]
        if path is not None:
            import cv2

            Path(path).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        return image

    def close(self):
        self._vis.destroy_window()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SnapshotWriter:
    """Snapshots of every ``every``-th frame of a tracking run, as ``folder/<frame>.png``: the
    frame's cloud and, where the estimate is ok, the estimated skeleton.

    Call it with each frame's ``(n, index, points, result)`` (``n`` counts frames from 0);
    ``close`` (or a ``with`` block) frees the hidden window.
    """

    def __init__(self, folder, arm, *, every=30, width=800, height=600):
        self.folder, self.arm, self.every = Path(folder), arm, every
        self._renderer = SnapshotRenderer(width, height)

    def __call__(self, n, index, points, result):
        if n % self.every or points is None:
            return
        skeleton = self.arm.key_points(result.angles) if result.status == "ok" else None
        self._renderer.render(points, skeleton, self.folder / f"{index:05d}.png")

    def close(self):
        self._renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
