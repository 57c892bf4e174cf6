"""Headless snapshots (like the paper's Fig. 4d): the arm cloud in the robot frame with the fitted
skeleton drawn over it, rendered by Open3D's Visualizer into a hidden window (Mesa EGL, no display).

Every snapshot is drawn from the same view of the robot frame (a three-quarter view from the
front left; ``view_from`` gives others), over the table's grid and the robot frame's axes, so
that two snapshots compare at a glance. The cloud's points are coloured by their distance from
the estimated arm's surface, so a fit that is off shows as warm colours. The robot log's
skeleton, where there is one, is drawn beside the estimate's in blue. A caption gives the frame,
its time, the angles, the error against the log and the status.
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
LOGGED_RGB = (0.1, 0.35, 0.95)
SURFACE_RGB = (0.62, 0.5, 0.88)
#: The table's grid: its spacing and extent (metres, robot frame), under the working space.
GRID_STEP = 0.05
GRID_EXTENT = ((-0.3, 0.45), (-0.35, 0.35))
#: Distances from the arm's surface (metres) at which a point's colour turns from green to
#: yellow to red: a point on the surface, one a few depth-noise widths off, one clearly off.
DISTANCE_RAMP_M = (0.0, 0.01, 0.02)


def view_from(azimuth_deg, elevation_deg, zoom=None):
    """A view of the working space from ``azimuth_deg`` (about the robot's z axis, from its x
    axis) and ``elevation_deg`` above the table, as :class:`SnapshotRenderer` takes it."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    view = {"front": [float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)),
                      float(np.sin(el))]}
    if zoom is not None:
        view["zoom"] = float(zoom)
    return view


def distance_colours(distances):
    """RGB (n, 3) in [0, 1] for distances (metres) from the arm's surface: green on it, yellow
    at :data:`DISTANCE_RAMP_M`'s middle, red beyond its end; grey where a distance is NaN."""
    d = np.asarray(distances, float)
    green, yellow, red = np.array([0.1, 0.7, 0.2]), np.array([0.95, 0.8, 0.1]), np.array([0.9, 0.1, 0.1])
    lo, mid, hi = DISTANCE_RAMP_M
    t1 = np.clip((d - lo) / (mid - lo), 0, 1)[:, None]
    t2 = np.clip((d - mid) / (hi - mid), 0, 1)[:, None]
    rgb = np.where(d[:, None] <= mid, green + (yellow - green) * t1, yellow + (red - yellow) * t2)
    rgb[~np.isfinite(d)] = 0.6
    return rgb


def surface_distances(arm, points, angles):
    """Each point's distance (metres) from the posed arm's moving links: from each link's axis,
    less its tube radius, never below zero; NaN for a point of the base or of the block that
    turns on it (``ArmModel.base_zone``'s cylinder, down to the table), which no link covers."""
    from o3dtrack.estimators.graphfit import SEGMENT_EDGE, moving_segments

    points = np.asarray(points, float).reshape(-1, 3)
    zone = arm.base_zone()
    segments = moving_segments(arm, np.asarray(angles, float))
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    t = np.einsum("nsk,sk->ns", points[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("sk,sk->s", ab, ab), 1e-12)
    nearest = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    gap = np.linalg.norm(points[:, None, :] - nearest, axis=2) - arm.link_radii[SEGMENT_EDGE][None]
    distances = np.maximum(gap.min(axis=1), 0.0)
    if zone is not None:
        radius, _, top = zone
        distances[(np.hypot(points[:, 0], points[:, 1]) < radius) & (points[:, 2] < top)] = np.nan
    return distances


def caption_lines(index=None, timestamp=None, angles=None, status=None, error_deg=None):
    """The caption of a snapshot: frame and time, the angles (degrees), the error against the
    log where known, and the status."""
    first = " ".join(part for part in (
        None if index is None else f"frame {index}",
        None if timestamp is None or not np.isfinite(timestamp) else f"t {timestamp:.2f} s",
        None if status is None else f"[{status}]") if part)
    lines = [first] if first else []
    if angles is not None:
        b, l, r = np.degrees(angles)
        lines.append(f"B {b:.1f}  L {l:.1f}  R {r:.1f} deg")
    if error_deg is not None:
        lines.append("vs log: " + "  ".join(f"{n} {e:+.1f}" for n, e in zip("BLR", error_deg))
                     + " deg")
    return lines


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
        self._context = [_grid(o3d), o3d.geometry.TriangleMesh.create_coordinate_frame(size=0.08)]

    def _meshes(self, skeleton, radius, rgb=SKELETON_RGB):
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
        mesh.paint_uniform_color(rgb)
        return mesh

    def _draw(self, geometries, context=True):
        """Render geometries in the fixed view, over the table's grid and the robot frame's axes
        (``context``); (height, width, 3) uint8."""
        o3d = self._o3d
        vis = self._vis
        vis.clear_geometries()
        # the working space's corners fix the framing, whatever the frame holds
        frame = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            np.array([[-0.3, -0.35, 0.0], [0.45, 0.35, 0.0], [0.0, 0.0, 0.45]])))
        frame.paint_uniform_color([1.0, 1.0, 1.0])
        vis.add_geometry(frame, reset_bounding_box=True)
        for g in (self._context if context else []) + list(geometries):
            vis.add_geometry(g, reset_bounding_box=False)
        control = vis.get_view_control()
        control.set_lookat(self.view["lookat"])
        control.set_front(self.view["front"])
        control.set_up(self.view["up"])
        control.set_zoom(self.view["zoom"])
        vis.poll_events()
        vis.update_renderer()
        return (np.asarray(vis.capture_screen_float_buffer(do_render=True)) * 255).astype(np.uint8)

    def render(self, points, skeleton=None, path=None, *, radius=0.004, surface=None,
               logged=None, distances=None, caption=(), side=None):
        """Render one frame: the cloud, then the skeleton drawn over it (never hidden by points).

        Parameters
        ----------
        points : ndarray, shape (n, 3), metres, robot frame
        skeleton : ndarray, shape (k, 3), optional
            Joint positions drawn as a chain of red tubes (``ArmModel.key_points``).
        path : str or Path, optional
            PNG to write.
        surface : ndarray, shape (m, 3), optional
            A learned arm surface posed at the estimate (``ArmShape.posed_surface``), drawn in
            orange among the cloud's points.
        logged : ndarray, shape (k, 3), optional
            The robot log's skeleton, drawn in blue beside the estimate's.
        distances : ndarray, shape (n,), metres, optional
            Each point's distance from the estimated arm (:func:`surface_distances`), which
            colours it (:func:`distance_colours`); without it, points are shaded by height.
        caption : sequence of str
            Lines written over the image's top left (:func:`caption_lines`).
        side : ndarray, shape (h, w, 3), uint8 RGB, optional
            The camera's own image, placed at the right at the render's height.

        Returns
        -------
        ndarray, shape (height, width (+ the side image's), 3), uint8
        """
        o3d = self._o3d
        points = np.asarray(points, float).reshape(-1, 3)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if len(points) and distances is not None:
            cloud.colors = o3d.utility.Vector3dVector(distance_colours(distances))
        elif len(points):
            z = points[:, 2]
            shade = np.clip((z - z.min()) / max(np.ptp(z), 1e-6), 0, 1)[:, None]
            cloud.colors = o3d.utility.Vector3dVector(0.15 + 0.45 * shade * np.array([[0.3, 0.6, 1.0]]))
        geometries = [cloud]
        if surface is not None and len(surface):
            learned = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(surface, float)))
            learned.paint_uniform_color(SURFACE_RGB)
            geometries.append(learned)
        image = self._draw(geometries)
        for chain, rgb in ((logged, LOGGED_RGB), (skeleton, SKELETON_RGB)):
            if chain is not None and len(chain) > 1:
                drawn = self._draw([self._meshes(np.asarray(chain, float), radius, rgb)],
                                   context=False)
                over = drawn.min(axis=2) < 250
                image[over] = drawn[over]
        image = _with_caption(image, caption)
        if side is not None:
            image = _beside(image, side)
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


def _grid(o3d):
    """The table's grid (light grey lines at :data:`GRID_STEP`) on the robot frame's z = 0."""
    (x0, x1), (y0, y1) = GRID_EXTENT
    xs = np.arange(x0, x1 + 1e-9, GRID_STEP)
    ys = np.arange(y0, y1 + 1e-9, GRID_STEP)
    ends = [[(x, y0, 0.0), (x, y1, 0.0)] for x in xs] + [[(x0, y, 0.0), (x1, y, 0.0)] for y in ys]
    points = np.array(ends, float).reshape(-1, 3)
    lines = np.arange(len(points)).reshape(-1, 2)
    grid = o3d.geometry.LineSet(o3d.utility.Vector3dVector(points), o3d.utility.Vector2iVector(lines))
    grid.paint_uniform_color([0.82, 0.82, 0.82])
    return grid


def _with_caption(image, lines):
    """``lines`` written on a white band over the image's top left."""
    if not lines:
        return image
    import cv2

    image = image.copy()
    height = 22 * len(lines) + 8
    width = 12 + 9 * max(len(line) for line in lines)
    image[:height, :min(width, image.shape[1])] = 255
    for k, line in enumerate(lines):
        cv2.putText(image, line, (8, 20 + 22 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1,
                    cv2.LINE_AA)
    return image


def _beside(image, side):
    """The camera's image, scaled to the render's height, placed at its right."""
    import cv2

    side = np.asarray(side, np.uint8)
    width = max(1, round(side.shape[1] * image.shape[0] / side.shape[0]))
    return np.hstack([image, cv2.resize(side, (width, image.shape[0]), interpolation=cv2.INTER_AREA)])


class SnapshotWriter:
    """Snapshots of every ``every``-th frame of a tracking run, as ``folder/<frame>.png``: the
    frame's cloud coloured by its distance from the estimated arm and, where the estimate is ok,
    the estimated skeleton; with the ``recording`` tracked, the frame's time and the robot log's
    skeleton and error too.

    Call it with each frame's ``(n, index, points, result)`` (``n`` counts frames from 0);
    ``close`` (or a ``with`` block) frees the hidden window.
    """

    def __init__(self, folder, arm, *, every=30, width=800, height=600, recording=None, view=None):
        self.folder, self.arm, self.every = Path(folder), arm, every
        self._renderer = SnapshotRenderer(width, height, view)
        self._stamps = self._logged = None
        if recording is not None:
            self._stamps = np.asarray(recording.timestamps, float)
            if recording.robot_state is not None:
                truth, inside = recording.state_at()
                self._logged = np.where(inside[:, None], truth, np.nan)

    def __call__(self, n, index, points, result, timestamp=None, logged_deg=None):
        if n % self.every or points is None:
            return
        if timestamp is None and self._stamps is not None and index < len(self._stamps):
            timestamp = self._stamps[index]
        if logged_deg is None and self._logged is not None and index < len(self._logged):
            logged_deg = self._logged[index]
        ok = result.status == "ok"
        skeleton = self.arm.key_points(result.angles) if ok else None
        logged = None
        error = None
        if logged_deg is not None and np.isfinite(logged_deg).all():
            logged = self.arm.key_points(np.radians(logged_deg))
            error = np.degrees(result.angles) - np.asarray(logged_deg) if ok else None
        self._renderer.render(
            points, skeleton, self.folder / f"{index:05d}.png", logged=logged,
            distances=surface_distances(self.arm, points, result.angles) if ok else None,
            caption=caption_lines(index, timestamp, result.angles if ok else None, result.status,
                                  error))

    def close(self):
        self._renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
