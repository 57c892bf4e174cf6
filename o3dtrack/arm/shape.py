"""The arm's shape, learned from a training run: each moving link's surface in its own frame.

The robot log gives every training frame's angles, so each arm point can be carried into the frame
of the link it lies on (``ArmModel.link_frames``). Over hundreds of frames seen from one camera the
points of a link pile up on its surface as a shell as thick as the depth noise. Learning a link's
surface is then:

1. assign each point to a link: on the first pass, the link in whose frame the most other frames
   put a point in the same 4 mm cell (a link's points stay put in its own frame and move in every
   other; the background moves in all of them), the nearest link tube (``links_mm`` radii) when
   there are too few frames to tell, or for an arm read from a URDF the nearest of its meshes
   (``ArmShape.from_meshes``); on the next pass, the nearest learned surface; on a pass by
   surfaces, points farther than the data's own spread (median + 4 robust sigmas) are dropped
   as mask errors;
2. bin the points in 2 mm voxels, and keep the voxels that many points share (a point of the
   background lands in a different link-frame place each frame; the surface does not move);
3. thin the shell: each voxel's centroid is projected onto the plane fitted to its neighbours
   within a few noise widths (one step of moving least squares); the spread across that plane is
   the surface noise, measured, and sets the neighbourhood;
4. tabulate the distance to the thinned surface on a 2 mm grid around the link, so that a point's
   distance to the posed arm is a trilinear lookup with its gradient.

Nothing of the simulator's shape (``surface_mm``) is read: the shape is what the camera saw. A
URDF's meshes are only where learning starts.
"""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial import cKDTree

from o3dtrack.arm import kernels
from o3dtrack.arm.model import LINKS, distance_to_segments
from o3dtrack.arm.urdf import mesh_area, surface_samples
from o3dtrack.errors import NPZ_ERRORS, ShapeError
from o3dtrack.runtime.signals import signals_held

VOXEL = 0.002
#: Grid margin around a link's surface: a point farther than this is scored by the distance to the
#: grid's edge plus the grid's value there, which still points the fit the right way.
MARGIN = 0.02
#: Neighbours a voxel's tangent plane is fitted to.
NEIGHBOURS = 20


def link_segments(arm):
    """Each link's axis segments in its own frame, (start, end) pairs, metres: the tubes the arm
    description's ``links_mm`` radii are about (the first pass's assignment)."""
    so, sh = arm.shoulder_offset, arm.shoulder_height
    fwd, down = arm.effector_forward, arm.effector_down
    return [
        [((0.0, 0.0, 0.0), (so, 0.0, sh))],
        [((0.0, 0.0, 0.0), (arm.lower_arm, 0.0, 0.0))],
        [((0.0, 0.0, 0.0), (arm.forearm, 0.0, 0.0))],
        [((0.0, 0.0, 0.0), (fwd, 0.0, 0.0)), ((fwd, 0.0, 0.0), (fwd, 0.0, -down))],
    ]


def _tube_distance(local, segments, radius):
    return np.abs(distance_to_segments(local, np.asarray(segments, float))[0] - radius)


def usable_frames(clouds, angles, frames, max_points):
    """The frames a run can teach the arm's shape with: a robot state and an arm (20 points or
    more). Returns the count of such frames, and at most ``frames`` of them spread over the run:
    their indices and their clouds, each an even spread of at most ``max_points`` points."""
    usable = np.flatnonzero(np.isfinite(angles).all(axis=1)
                            & np.array([len(c) >= 20 for c in clouds]))
    pick = usable[np.linspace(0, len(usable) - 1, min(frames, len(usable))).astype(int)]
    picked = []
    for i in pick:
        c = np.asarray(clouds[i], float)
        if len(c) > max_points:
            c = c[np.linspace(0, len(c) - 1, max_points).astype(int)]
        picked.append(c)
    return len(usable), pick, picked


class ArmShape:
    """Learned link surfaces, each a distance grid in its link's frame.

    Attributes
    ----------
    arm : o3dtrack.arm.model.ArmModel
    origins : ndarray, shape (4, 3)
        Each grid's first node, link frame, metres.
    shapes : ndarray, shape (4, 3), int
        Grid nodes along x, y, z.
    grids : list of ndarray
        Signed distance (metres) from each node to the link's surface, positive on the side
        the camera saw it from.
    surfaces : list of ndarray, each (m, 3)
        The thinned surface samples (link frame), for drawing and the coverage term.
    normals : list of ndarray, each (m, 3)
        Their unit normals, toward the side the camera saw.
    noise : float, metres
        Median spread of the points across the surface (depth noise and calibration together).
    frames : int
        Training frames learned from.
    """

    def __init__(self, arm, origins, shapes, grids, surfaces, normals, noise, frames, voxel=VOXEL):
        self.arm, self.voxel = arm, float(voxel)
        self.origins = np.asarray(origins, float)
        self.shapes = np.asarray(shapes, np.int64)
        self.grids = [np.asarray(g, np.float32) for g in grids]
        self.surfaces = [np.asarray(s, float) for s in surfaces]
        self.normals = [np.asarray(n, float) for n in normals]
        self.noise, self.frames = float(noise), int(frames)
        sizes = [g.size for g in self.grids]
        self._flat = np.concatenate([g.ravel() for g in self.grids]).astype(float)
        self._offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)

    # ------------------------------------------------------------------ queries
    def local_distance(self, local, *, gradient=False):
        """Signed distance of points to each link's surface, points given in each link's frame.

        Parameters
        ----------
        local : ndarray, shape (4, n, 3), metres
        gradient : bool

        Returns
        -------
        distance : ndarray, shape (4, n)
        grad : ndarray, shape (4, n, 3), link frames (with ``gradient``)
        """
        n = local.shape[1]
        link = np.repeat(np.arange(len(LINKS)), n)
        out = self._lookup(local.reshape(-1, 3), link, gradient)
        if not gradient:
            return out.reshape(len(LINKS), n)
        return out[0].reshape(len(LINKS), n), out[1].reshape(len(LINKS), n, 3)

    def _lookup(self, local, link, gradient):
        """Trilinear lookup of each point (n, 3) in the grid of its link (n,), link frame; past
        a grid's edge, the edge's value plus the distance to it."""
        distance, grad = kernels.lookup(*self.grid_arrays(), np.ascontiguousarray(local, float),
                                        np.ascontiguousarray(link, np.int64))
        return (distance, grad) if gradient else distance

    def grid_arrays(self):
        """The grids as :func:`o3dtrack.arm.kernels.lookup` takes them: all values in one array, each
        grid's first index, node counts, first node, voxel."""
        return self._flat, self._offset, self.shapes, self.origins, self.voxel

    def nearest_link(self, points, frames):
        """The link (n,) whose learned surface is nearest each robot-frame point, the arm posed
        with ``frames`` (``ArmModel.link_frames``)."""
        return kernels.nearest_link(*self.grid_arrays(), np.ascontiguousarray(points, float),
                                    np.ascontiguousarray(frames, float))

    def link_labels(self, points, angles):
        """Which moving link each robot-frame point (n, 3) lies on, the arm at ``angles``: the
        nearest learned surface, or -1 for a point farther than the grid's ``MARGIN`` from every
        link (the base, stray points), which moves with none."""
        points = np.asarray(points, float)
        if not len(points):
            return np.empty(0, np.int64)
        frames = self.arm.link_frames(np.asarray(angles, float))
        link = self.nearest_link(points, frames)
        d, _ = self.link_distance(points, link, frames)
        return np.where(np.abs(d) < MARGIN, link, -1)

    def link_distance(self, points, link, frames):
        """Signed distance of robot-frame points (n, 3) to the surface of a given link each (n,),
        and its gradient by the point (n, 3), robot frame."""
        R, o = frames[link, :3, :3], frames[link, :3, 3]
        local = np.einsum("nji,nj->ni", R, points - o)
        d, g = self._lookup(local, link, True)
        return d, np.einsum("nij,nj->ni", R, g)

    def distance(self, points, angles, *, jacobian=False):
        """Signed distance of robot-frame points to the arm posed at ``angles``: the nearest
        link's.

        Parameters
        ----------
        points : ndarray, shape (n, 3), robot frame, metres
        angles : ndarray, shape (3,), radians
        jacobian : bool
            Also return the derivative by the angles (the nearest link held, as it does not
            change to first order).

        Returns
        -------
        distance : ndarray, shape (n,)
        link : ndarray, shape (n,), int
        jac : ndarray, shape (n, 3) (with ``jacobian``)
        """
        frames, omega, offset = self.arm.link_motion(angles)
        link = self.nearest_link(points, frames)
        if not jacobian:
            return self.link_distance(points, link, frames)[0], link
        # the graph fit's own kernel: moving a link moves its surface under a fixed point the
        # other way
        d, jac = kernels.fit_point_terms(*self.grid_arrays(), np.ascontiguousarray(points, float),
                                         link, frames, omega, offset)
        return d, link, jac

    def point_gradient(self, points, angles):
        """Signed distance of robot-frame points (n, 3) to the arm at ``angles``, and its
        gradient by the points' positions (n, 3), robot frame."""
        frames = self.arm.link_frames(np.asarray(angles, float))
        return self.link_distance(points, self.nearest_link(points, frames), frames)

    def samples(self, per_link=64):
        """An even spread of each link's surface: points (m, 3), normals (m, 3), link (m,)."""
        pick = [np.linspace(0, len(s) - 1, min(per_link, len(s))).astype(int) for s in self.surfaces]
        return (np.concatenate([s[i] for s, i in zip(self.surfaces, pick)]),
                np.concatenate([n[i] for n, i in zip(self.normals, pick)]),
                np.concatenate([np.full(len(i), k) for k, i in enumerate(pick)]))

    def posed_surface(self, angles):
        """The learned surface samples posed at ``angles``, robot frame, and their link index."""
        frames = self.arm.link_frames(np.asarray(angles, float))
        points = [s @ T[:3, :3].T + T[:3, 3] for s, T in zip(self.surfaces, frames)]
        return np.concatenate(points), np.repeat(np.arange(len(LINKS)), [len(s) for s in points])

    # ------------------------------------------------------------------ learning
    @classmethod
    def learn(cls, arm, clouds, angles, viewpoints, *, frames=400, max_points=800, passes=2,
              voxel=VOXEL, progress=None):
        """Learn the link surfaces from arm clouds (robot frame) and the robot's angles.

        Parameters
        ----------
        clouds : list of ndarray (n_i, 3), robot frame
            The points the tracker fits (its ``link_points``).
        angles : ndarray, shape (n, 3), radians, NaN where the log has no state
        viewpoints : ndarray, shape (3,) or (n, 3), robot frame
            The camera's position for each cloud: a surface's outside is the side it was seen
            from.
        frames : int
            At most this many frames, spread over the run.
        max_points : int
            Points per frame, an even spread of its cloud.
        passes : int
            Assign-and-learn rounds (the first from the link tubes).
        """
        angles = np.asarray(angles, float)
        viewpoints = np.broadcast_to(np.asarray(viewpoints, float), (len(clouds), 3))
        usable, pick, picked = usable_frames(clouds, angles, frames, max_points)
        if usable < 10:
            raise ShapeError(f"only {usable} frames with an arm and a robot state; the arm's "
                             "shape needs a training run")
        local, views = [], []  # per frame: (4, n, 3) the points, and unit vectors to the camera,
        for i, c in zip(pick, picked):  # in every link's frame
            inv = np.linalg.inv(arm.link_frames(angles[i]))
            view = viewpoints[i] - c
            view /= np.linalg.norm(view, axis=1, keepdims=True)
            local.append(np.einsum("kij,nj->kni", inv[:, :3, :3], c) + inv[:, None, :3, 3])
            views.append(np.einsum("kij,nj->kni", inv[:, :3, :3], view))
        owner = np.repeat(np.arange(len(picked)), [len(c) for c in picked])
        local, views = np.concatenate(local, axis=1), np.concatenate(views, axis=1)
        if arm.meshes is not None:  # the arm's own meshes say where each link is
            link, keep = _nearest_surface(cls.from_meshes(arm, voxel=voxel), local)
        else:
            link, keep = _rigid_assignment(local, owner, voxel)
        if link is None:  # too few frames to tell the links apart by motion: the tubes do
            segments = link_segments(arm)
            radius = np.asarray(arm.link_radii, float)
            d = np.stack([_tube_distance(local[k], segments[k], radius[k])
                          for k in range(len(LINKS))])
            link, keep = d.argmin(axis=0), np.ones(local.shape[1], bool)
        shape = None
        for round_ in range(passes):
            shape = cls._from_points(arm, [(local[k][(link == k) & keep], views[k][(link == k) & keep])
                                           for k in range(len(LINKS))], len(pick), voxel)
            if round_ + 1 < passes:
                link, keep = _nearest_surface(shape, local)
            if progress is not None:
                progress(round_ + 1)
        return shape

    @classmethod
    def _from_points(cls, arm, per_link, frames, voxel):
        surfaces, normals, noises = [], [], []
        for k, (points, views) in enumerate(per_link):
            if len(points) < 50:
                raise ShapeError(f"the {LINKS[k]} was seen too little to learn its shape "
                                 f"({len(points)} points); is it in view in the training run?")
            surface, normal, noise = _thin_surface(points, views, voxel)
            if len(surface) < 10:
                raise ShapeError(f"the {LINKS[k]} was seen too little to learn its shape (no "
                                 "surface the frames agree on); is it in view in the training run?")
            surfaces.append(surface)
            normals.append(normal)
            noises.append(noise)
        return cls._from_surfaces(arm, surfaces, normals, float(np.median(noises)), frames, voxel)

    @classmethod
    def _from_surfaces(cls, arm, surfaces, normals, noise, frames, voxel):
        """The shape of each link's surface samples and their normals: their distance grids."""
        grids = [_distance_grid(s, n, voxel) for s, n in zip(surfaces, normals)]
        return cls(arm, [g[0] for g in grids], [g[1] for g in grids], [g[2] for g in grids],
                   surfaces, normals, noise, frames, voxel)

    @classmethod
    def from_meshes(cls, arm, *, voxel=VOXEL):
        """The shape an arm's meshes give (an arm read from a URDF), learned from no frames:
        each link's surface sampled about once a voxel, with the triangles' outward normals.
        Its noise is 0, as a mesh has none; the depth's is the data's to tell."""

        if arm.meshes is None:
            raise ShapeError("this arm description has no meshes (a URDF's) to take a shape from")
        rng = np.random.default_rng(0)
        surfaces, normals = [], []
        for name in LINKS:
            vertices, triangles = arm.meshes[name][:2]
            count = int(8 * mesh_area(vertices, triangles) / voxel ** 2) + 100
            points, normal = surface_samples(vertices, triangles, count, rng, normals=True)
            # one sample a voxel: the first to land in it
            _, first = np.unique(np.floor(points / voxel).astype(np.int64), axis=0,
                                 return_index=True)
            surfaces.append(points[np.sort(first)])
            normals.append(normal[np.sort(first)])
        return cls._from_surfaces(arm, surfaces, normals, 0.0, 0, voxel)

    # ------------------------------------------------------------------ files
    def save(self, path):
        meta = {"voxel": self.voxel, "noise": self.noise, "frames": self.frames,
                "links": list(LINKS)}
        arrays = {"origins": self.origins, "shapes": self.shapes}
        for k, name in enumerate(LINKS):
            arrays[f"grid_{name}"] = self.grids[k].astype(np.float16)
            arrays[f"surface_{name}"] = self.surfaces[k].astype(np.float32)
            arrays[f"normal_{name}"] = self.normals[k].astype(np.float32)
        np.savez_compressed(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path, arm):
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta["links"] != list(LINKS):
                    raise ShapeError(f"{path}: links {meta['links']}, expected {list(LINKS)}")
                return cls(arm, data["origins"], data["shapes"],
                           [data[f"grid_{n}"].astype(np.float32) for n in LINKS],
                           [data[f"surface_{n}"] for n in LINKS],
                           [data[f"normal_{n}"] for n in LINKS], meta["noise"], meta["frames"],
                           meta["voxel"])
        except FileNotFoundError:
            raise ShapeError(f"{path}: shape file not found") from None
        except NPZ_ERRORS as exc:
            raise ShapeError(f"{path}: unreadable shape file ({exc})") from None


def _nearest_surface(shape, local):
    """Each point's link (n,): the one whose surface is nearest; and which to keep (n,): those
    no farther than the data's own spread (median + 4 robust sigmas), the rest being mask
    errors. ``local`` (4, n, 3): the points in each link's frame."""
    d = np.abs(shape.local_distance(local))
    link = d.argmin(axis=0)
    best = d[link, np.arange(len(link))]
    med = np.median(best)
    return link, best < med + 4 * 1.4826 * np.median(np.abs(best - med))


def _distance_grid(surface, normal, voxel):
    """The signed distance to surface samples (m, 3) with unit normals on a grid about them:
    (first node (3,), nodes along each axis (3,), grid (float32))."""
    lo = surface.min(axis=0) - MARGIN
    hi = surface.max(axis=0) + MARGIN
    n = np.ceil((hi - lo) / voxel).astype(int) + 1
    axes = [lo[j] + voxel * np.arange(n[j]) for j in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    with signals_held():  # its threads write into the result (see signals_held)
        _, nearest = cKDTree(surface).query(nodes, workers=-1)
    rel = nodes - surface[nearest]
    across = np.einsum("nj,nj->n", rel, normal[nearest])
    lateral = np.sqrt(np.maximum(np.einsum("nj,nj->n", rel, rel) - across ** 2, 0))
    # across the surface: the signed distance to the sample's tangent plane, exact between
    # samples; beyond the samples' spacing it grows into the distance to them
    grid = np.sign(across) * np.hypot(across, np.maximum(lateral - 1.5 * voxel, 0))
    return lo, n, grid.reshape(n).astype(np.float32)


def _rigid_assignment(local, owner, voxel, cell_voxels=2):
    """Each point's link: the one in whose frame the most other frames put a point near it.

    A point of link k lands at the same place in link k's frame in every frame that sees it; in
    any other link's frame it moves with the joints between the two, and the background moves in
    every link frame. So the count of distinct frames sharing a point's cell (``cell_voxels``
    voxels wide) in each link's frame says which link carries it, with no assumed shape. Points
    whose best count is no better than what scattered points reach are left out.

    Returns (link (n,), keep (n,) bool), or (None, None) when there are too few frames.
    """
    frames = int(owner.max()) + 1 if len(owner) else 0
    if frames < 20:
        return None, None
    size = cell_voxels * voxel
    counts = []
    for points in local:
        cell = np.floor(points / size).astype(np.int64)
        cell -= cell.min(axis=0)
        key = (cell[:, 0] * (cell[:, 1].max() + 1) + cell[:, 1]) * (cell[:, 2].max() + 1) + cell[:, 2]
        _, cell_id = np.unique(key, return_inverse=True)
        seen = np.unique(cell_id.ravel() * frames + owner)  # (cell, frame) pairs
        per_cell = np.bincount(seen // frames, minlength=int(cell_id.max()) + 1)
        counts.append(per_cell[cell_id.ravel()])
    counts = np.stack(counts)
    link = counts.argmax(axis=0)
    best = counts[link, np.arange(len(link))]
    # the background and other links' points scatter: their best counts are the second-best
    # counts of the arm's points, so a point must beat the typical runner-up
    runner_up = np.sort(counts, axis=0)[-2]
    keep = best > np.median(runner_up)
    return link, keep


def _thin_surface(points, views, voxel):
    """The link's surface from its accumulated points: voxel centroids many points share, each
    moved along its surface normal to the mean of the centroids in a thin column through it.

    The column (1.5 voxels wide) keeps the thinning unbiased on curved parts: a mean over a wide
    patch (a plane fit) would sit inside a rod or a rounded edge, and the fit would then pull every
    point inward. Each normal points to the side the surface was seen from (``views``: unit
    vectors from each point to its camera). Returns (samples (m, 3), normals (m, 3), noise), noise
    being the median spread of the centroids along the normals.
    """
    cell = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.stack([np.bincount(inverse, points[:, j]) for j in range(3)], axis=1)
    centroids = sums / counts[:, None]
    seen = np.stack([np.bincount(inverse, views[:, j]) for j in range(3)], axis=1)
    # a surface voxel is shared by points of many frames; keep those well above the sparse
    # scatter of mask errors, relative to how densely this link's surface was seen
    floor = max(3.0, 0.02 * np.percentile(counts, 90))
    strong = counts >= floor
    if strong.sum() < NEIGHBOURS:
        strong = counts >= 1
    centroids, counts, seen = centroids[strong], counts[strong].astype(float), seen[strong]
    k = min(2 * NEIGHBOURS, len(centroids))
    with signals_held():
        dist, idx = cKDTree(centroids).query(centroids, k=k, workers=-1)
    w = counts[idx]
    rel = centroids[idx] - centroids[:, None]
    noise = 2 * voxel
    for _ in range(2):  # the neighbourhood follows the spread it measures
        wk = w * (dist < max(2 * voxel, 3 * noise))
        mean = np.einsum("mk,mkj->mj", wk, rel) / wk.sum(axis=1, keepdims=True)
        centred = rel - mean[:, None]
        cov = np.einsum("mk,mki,mkj->mij", wk, centred, centred) / wk.sum(axis=1)[:, None, None]
        normal = np.linalg.eigh(cov)[1][:, :, 0]
        along = np.einsum("mkj,mj->mk", rel, normal)
        lateral = np.sqrt(np.maximum(np.einsum("mkj,mkj->mk", rel, rel) - along ** 2, 0))
        wc = wk * (lateral < 1.5 * voxel)
        offset = (wc * along).sum(axis=1) / wc.sum(axis=1)
        spread = np.sqrt((wc * (along - offset[:, None]) ** 2).sum(axis=1) / wc.sum(axis=1))
        noise = float(np.median(spread))
    normal *= np.where(np.einsum("mj,mj->m", normal, seen) < 0, -1.0, 1.0)[:, None]
    # a surface has neighbours all round; a few voxels of strays off it have far fewer than
    # the surface's typical sample (however densely this run saw it)
    near = (dist < 3 * voxel).sum(axis=1)
    solid = near >= 0.25 * np.median(near)
    return (centroids + offset[:, None] * normal)[solid], normal[solid], noise
