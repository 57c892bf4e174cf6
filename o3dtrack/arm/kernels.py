"""Compiled inner loops of the graph fit with a learned shape.

Each of the fit's residual evaluations looks up a few hundred points in the learned distance grids
and poses a few hundred surface samples. As NumPy array expressions, that costs most of a
millisecond, spent in some forty small temporary arrays rather than in arithmetic; compiled by
Numba, one loop over the points does it. The compiled code is cached beside this file (or in
Numba's user cache where that is read-only), so only the first run on a machine compiles.

Conventions as in :mod:`o3dtrack.arm.shape` and :mod:`o3dtrack.arm.model`: ``frames`` (4, 4, 4) link to
robot; ``omega``, ``offset`` (4, 3, 3) [link, angle, xyz] as ``ArmModel.link_motion`` gives them,
so that a point p fixed to link k moves with angle j at ``cross(omega[k, j], p) + offset[k, j]``.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.core import event

from o3dtrack.runtime.signals import SignalHold


class _HeldWhileCompiling(event.Listener):
    """Ctrl-C or SIGTERM while Numba compiles is held until it is done. LLVM calls back into
    Python as it compiles (to cache the object code), and an interrupt raised in that ctypes
    callback is swallowed: the signal was lost, or the process crashed. Held, it stops the
    command as soon as the compiler lets go (a first run on a machine compiles for seconds)."""

    def __init__(self):
        self._hold = SignalHold()

    def on_start(self, event):
        self._hold.hold()

    def on_end(self, event):
        self._hold.release()


event.register("numba:compiler_lock", _HeldWhileCompiling())


@njit(cache=True, nogil=True)
def _lookup_one(flat, start, nx, ny, nz, ox, oy, oz, voxel, px, py, pz, grad):
    """Trilinear signed distance at (px, py, pz) in one grid (nodes nx, ny, nz from ``start`` in
    ``flat``, first node at (ox, oy, oz)); past the grid's edge, the edge's value plus the
    distance to it. Writes the gradient into ``grad`` (3,)."""
    g = ((px - ox) / voxel, (py - oy) / voxel, (pz - oz) / voxel)
    top = (nx - 1.0 - 1e-6, ny - 1.0 - 1e-6, nz - 1.0 - 1e-6)
    inside = (min(max(g[0], 0.0), top[0]), min(max(g[1], 0.0), top[1]), min(max(g[2], 0.0), top[2]))
    out = ((g[0] - inside[0]) * voxel, (g[1] - inside[1]) * voxel, (g[2] - inside[2]) * voxel)
    ix, iy, iz = int(np.floor(inside[0])), int(np.floor(inside[1])), int(np.floor(inside[2]))
    fx, fy, fz = inside[0] - ix, inside[1] - iy, inside[2] - iz
    sx, sy = ny * nz, nz
    b = start + ix * sx + iy * sy + iz
    c000, c001 = flat[b], flat[b + 1]
    c010, c011 = flat[b + sy], flat[b + sy + 1]
    c100, c101 = flat[b + sx], flat[b + sx + 1]
    c110, c111 = flat[b + sx + sy], flat[b + sx + sy + 1]
    c00 = c000 + (c001 - c000) * fz
    c01 = c010 + (c011 - c010) * fz
    c10 = c100 + (c101 - c100) * fz
    c11 = c110 + (c111 - c110) * fz
    c0 = c00 + (c01 - c00) * fy
    c1 = c10 + (c11 - c10) * fy
    value = c0 + (c1 - c0) * fx
    off = np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    sign = -1.0 if value < 0 else 1.0
    if off > 0:
        grad[0], grad[1], grad[2] = sign * out[0] / off, sign * out[1] / off, sign * out[2] / off
    else:
        grad[0] = (c1 - c0) / voxel
        grad[1] = ((c01 - c00) * (1 - fx) + (c11 - c10) * fx) / voxel
        grad[2] = (((c001 - c000) * (1 - fy) + (c011 - c010) * fy) * (1 - fx)
                   + ((c101 - c100) * (1 - fy) + (c111 - c110) * fy) * fx) / voxel
    return value + sign * off


@njit(cache=True, nogil=True)
def lookup(flat, starts, shapes, origins, voxel, local, link):
    """Signed distance (n,) and its gradient (n, 3), link frame, of points ``local`` (n, 3) each
    in the grid of its ``link`` (n,)."""
    n = local.shape[0]
    distance = np.empty(n)
    grad = np.empty((n, 3))
    for i in range(n):
        k = link[i]
        distance[i] = _lookup_one(flat, starts[k], shapes[k, 0], shapes[k, 1], shapes[k, 2],
                                  origins[k, 0], origins[k, 1], origins[k, 2], voxel,
                                  local[i, 0], local[i, 1], local[i, 2], grad[i])
    return distance, grad


@njit(cache=True, nogil=True, inline="always")
def _posed_lookup(flat, starts, shapes, origins, voxel, frames, k, point, grad):
    """:func:`_lookup_one` of a robot-frame point (3,) in the grid of link ``k``, posed by its
    ``frames[k]`` (4, 4): the point taken into the link's frame by R^T (p - o). The gradient
    written into ``grad`` is in the link's frame."""
    rel0 = point[0] - frames[k, 0, 3]
    rel1 = point[1] - frames[k, 1, 3]
    rel2 = point[2] - frames[k, 2, 3]
    lx = frames[k, 0, 0] * rel0 + frames[k, 1, 0] * rel1 + frames[k, 2, 0] * rel2
    ly = frames[k, 0, 1] * rel0 + frames[k, 1, 1] * rel1 + frames[k, 2, 1] * rel2
    lz = frames[k, 0, 2] * rel0 + frames[k, 1, 2] * rel1 + frames[k, 2, 2] * rel2
    return _lookup_one(flat, starts[k], shapes[k, 0], shapes[k, 1], shapes[k, 2],
                       origins[k, 0], origins[k, 1], origins[k, 2], voxel, lx, ly, lz, grad)


@njit(cache=True, nogil=True)
def nearest_link(flat, starts, shapes, origins, voxel, points, frames):
    """The link (n,) whose surface is nearest each robot-frame point (n, 3), the arm posed by
    link ``frames`` (k, 4, 4): the least absolute signed distance, the first link on a tie."""
    n, k = points.shape[0], frames.shape[0]
    link = np.zeros(n, np.int64)
    grad = np.empty(3)
    for i in range(n):
        best = np.inf
        for j in range(k):
            d = abs(_posed_lookup(flat, starts, shapes, origins, voxel, frames, j, points[i],
                                  grad))
            if d < best:
                best, link[i] = d, j
    return link


@njit(cache=True, nogil=True)
def fit_point_terms(flat, starts, shapes, origins, voxel, points, link, frames, omega, offset):
    """Each robot-frame point's (n, 3) signed distance (n,) to the posed surface of its link (n,)
    and the distance's derivative by the angles (n, 3): the link moving under a fixed point
    moves its surface the other way."""
    n = points.shape[0]
    distance = np.empty(n)
    jac = np.empty((n, 3))
    gl = np.empty(3)
    for i in range(n):
        k = link[i]
        distance[i] = _posed_lookup(flat, starts, shapes, origins, voxel, frames, k, points[i], gl)
        g0 = frames[k, 0, 0] * gl[0] + frames[k, 0, 1] * gl[1] + frames[k, 0, 2] * gl[2]
        g1 = frames[k, 1, 0] * gl[0] + frames[k, 1, 1] * gl[1] + frames[k, 1, 2] * gl[2]
        g2 = frames[k, 2, 0] * gl[0] + frames[k, 2, 1] * gl[1] + frames[k, 2, 2] * gl[2]
        for j in range(3):
            jac[i, j] = -(g0 * _velocity(omega, offset, k, j, 0, points[i])
                          + g1 * _velocity(omega, offset, k, j, 1, points[i])
                          + g2 * _velocity(omega, offset, k, j, 2, points[i]))
    return distance, jac


@njit(cache=True, nogil=True, inline="always")
def _velocity(omega, offset, k, j, axis, p):
    """Component ``axis`` of cross(omega[k, j], p) + offset[k, j]."""
    w = omega[k, j]
    if axis == 0:
        return w[1] * p[2] - w[2] * p[1] + offset[k, j, 0]
    if axis == 1:
        return w[2] * p[0] - w[0] * p[2] + offset[k, j, 1]
    return w[0] * p[1] - w[1] * p[0] + offset[k, j, 2]


@njit(cache=True, nogil=True)
def posed_samples(samples, normals, which, frames, viewpoints, zone):
    """The surface samples (m, 3) of links ``which`` (m,) posed by ``frames`` (robot frame), and
    which of them face one of the ``viewpoints`` (v, 3) and lie outside the base zone
    (``zone``: radius, bottom, top; a radius of 0 for none)."""
    m = samples.shape[0]
    posed = np.empty((m, 3))
    seen = np.zeros(m, np.bool_)
    for i in range(m):
        k = which[i]
        normal = np.empty(3)
        for a in range(3):
            posed[i, a] = (frames[k, a, 0] * samples[i, 0] + frames[k, a, 1] * samples[i, 1]
                           + frames[k, a, 2] * samples[i, 2] + frames[k, a, 3])
            normal[a] = (frames[k, a, 0] * normals[i, 0] + frames[k, a, 1] * normals[i, 1]
                         + frames[k, a, 2] * normals[i, 2])
        radius, bottom, top = zone[0], zone[1], zone[2]
        if (radius > 0 and posed[i, 0] ** 2 + posed[i, 1] ** 2 < radius ** 2
                and bottom < posed[i, 2] < top):
            continue
        for v in range(viewpoints.shape[0]):
            facing = 0.0
            for a in range(3):
                facing += normal[a] * (viewpoints[v, a] - posed[i, a])
            if facing > 0:
                seen[i] = True
                break
    return posed, seen


@njit(cache=True, nogil=True, inline="always")
def _saturate(d, scale):
    """``d`` saturated as scale * tanh(d / scale), and its slope by ``d``; ``d`` itself, with
    slope 1, where ``scale`` <= 0."""
    if scale <= 0:
        return d, 1.0
    t = np.tanh(d / scale)
    return scale * t, 1.0 - t * t


@njit(cache=True, nogil=True)
def seen_terms(posed, which, partners, distance, omega, offset, scale):
    """Each posed sample's (m, 3) gap to its nearest cloud point ``partners`` (m, 3) at
    ``distance`` (m,), and the gap's derivative by the angles (m, 3); with ``scale`` > 0 the gap
    saturates as scale * tanh(gap / scale)."""
    m = posed.shape[0]
    gap = np.empty(m)
    jac = np.empty((m, 3))
    for i in range(m):
        k, d = which[i], distance[i]
        inv = 1.0 / max(d, 1e-12)
        u0 = (posed[i, 0] - partners[i, 0]) * inv
        u1 = (posed[i, 1] - partners[i, 1]) * inv
        u2 = (posed[i, 2] - partners[i, 2]) * inv
        d, slope = _saturate(d, scale)
        gap[i] = d
        for j in range(3):
            jac[i, j] = slope * (u0 * _velocity(omega, offset, k, j, 0, posed[i])
                                 + u1 * _velocity(omega, offset, k, j, 1, posed[i])
                                 + u2 * _velocity(omega, offset, k, j, 2, posed[i]))
    return gap, jac


@njit(cache=True, nogil=True)
def graph_terms(weights, key, dkey, centres, radius, hinge):
    """Each graph point's (``weights`` (g, 6) of the key points ``key`` (6, 3), their Jacobian
    ``dkey`` (6, 3, 3)) distance to its nearest centre less its ``radius`` (g,), and the derivative
    by the angles (g, 3), and the graph points themselves (g, 3). With ``hinge`` only the part
    beyond the radius counts."""
    g, c = weights.shape[0], centres.shape[0]
    out = np.empty(g)
    jac = np.zeros((g, 3))
    points = np.zeros((g, 3))
    for i in range(g):
        p = points[i]
        for k in range(key.shape[0]):
            for a in range(3):
                p[a] += weights[i, k] * key[k, a]
        best, pick = np.inf, 0
        for j in range(c):
            d2 = ((p[0] - centres[j, 0]) ** 2 + (p[1] - centres[j, 1]) ** 2
                  + (p[2] - centres[j, 2]) ** 2)
            if d2 < best:
                best, pick = d2, j
        dist = np.sqrt(best)
        out[i] = dist - radius[i]
        if hinge and out[i] <= 0:
            out[i] = 0.0
            continue
        inv = 1.0 / max(dist, 1e-12)
        for a in range(3):
            u = (p[a] - centres[pick, a]) * inv
            for k in range(key.shape[0]):
                w = weights[i, k]
                if w != 0:
                    for q in range(3):
                        jac[i, q] += u * w * dkey[k, a, q]
    return out, jac, points


def arm_dimensions(arm):
    """An ``ArmModel``'s lengths as :func:`arm_motion` takes them (metres)."""
    return np.array([arm.shoulder_offset, arm.shoulder_height, arm.lower_arm, arm.forearm,
                     arm.effector_forward, arm.effector_down], float)


@njit(cache=True, nogil=True)
def arm_motion(angles, dims):
    """One state's kinematics at once: ``ArmModel.key_points`` (6, 3) with their Jacobian
    (6, 3, 3), and ``ArmModel.link_motion``'s frames (4, 4, 4), omega and offset (4, 3, 3);
    ``dims`` from :func:`arm_dimensions`."""
    so, sh, lower, fore, forward, down = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]
    theta = angles[0] - np.pi / 2
    u = np.array([np.cos(theta), np.sin(theta), 0.0])
    v = np.array([-u[1], u[0], 0.0])
    z = np.array([0.0, 0.0, 1.0])
    cl, sl, cr, sr = np.cos(angles[1]), np.sin(angles[1]), np.cos(angles[2]), np.sin(angles[2])
    key = np.zeros((6, 3))
    key[1] = so * u + sh * z
    key[2] = key[1] + lower * (cl * u + sl * z)
    key[3] = key[2] + fore * (cr * u - sr * z)
    key[4] = key[3] + forward * u
    key[5] = key[4] - down * z
    dkey = np.zeros((6, 3, 3))
    for k in range(6):
        along = key[k, 0] * u[0] + key[k, 1] * u[1]
        dkey[k, :, 0] = along * v
        if k >= 2:
            dkey[k, :, 1] = lower * (-sl * u + cl * z)
        if k >= 3:
            dkey[k, :, 2] = fore * (-sr * u - cr * z)
    frames = np.zeros((4, 4, 4))
    xs = (u, cl * u + sl * z, cr * u - sr * z, u)
    ups = (z, cl * z - sl * u, cr * z + sr * u, z)
    for k in range(4):
        frames[k, :3, 0], frames[k, :3, 1], frames[k, :3, 2] = xs[k], v, ups[k]
        frames[k, :3, 3] = key[k]
        frames[k, 3, 3] = 1.0
    omega, offset = np.zeros((4, 3, 3)), np.zeros((4, 3, 3))
    omega[:, 0, 2] = 1.0
    omega[1, 1] = -v
    offset[1, 1] = _v_cross(v, key[1])
    offset[2, 1] = offset[3, 1] = -_v_cross(v, key[2] - key[1])
    omega[2, 2] = v
    offset[2, 2] = -_v_cross(v, key[2])
    offset[3, 2] = _v_cross(v, key[3] - key[2])
    return key, dkey, frames, omega, offset


@njit(cache=True, nogil=True)
def _v_cross(v, p):
    """cross(v, p) for a horizontal v."""
    return np.array([v[1] * p[2], -v[0] * p[2], v[0] * p[1] - v[1] * p[0]])


class CellGrid:
    """Nearest-neighbour queries among a frame's points by a uniform grid of cells.

    The fit asks, every evaluation, for the cloud point nearest each of a few hundred posed surface
    samples, and only up to a reach (beyond it a sample's pull has saturated). Binning the points
    in cells about the reach's size and searching rings of cells outward answers that exactly, in
    a fraction of what a KD-tree's build and queries cost at these sizes.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
    cell : float
        Cell edge, metres; raised where the points span more than 64 cells, which keeps the grid
        small whatever the cloud holds.
    """

    def __init__(self, points, cell=0.01):
        points = np.ascontiguousarray(points, float)
        if len(points) == 0:
            raise ValueError("a cell grid needs at least one point")
        span = float((points.max(axis=0) - points.min(axis=0)).max())
        self.cell = max(float(cell), span / 63.0)
        self.origin, self.dims, self.points, self.starts = _cell_grid(points, self.cell)

    def nearest(self, queries, reach=np.inf):
        """Distance (m,) and nearest point (m, 3) for each query (m, 3). A query with no point
        within ``reach`` gets ``reach`` and itself as its partner (no direction to pull)."""
        return _nearest(self.origin, self.dims, self.cell, self.points, self.starts,
                        np.ascontiguousarray(queries, float), float(reach))


@njit(cache=True, nogil=True)
def _cell_grid(points, cell):
    n = points.shape[0]
    origin = np.empty(3)
    dims = np.empty(3, np.int64)
    for a in range(3):
        origin[a] = points[:, a].min()
        dims[a] = int(np.floor((points[:, a].max() - origin[a]) / cell)) + 1
    ids = np.empty(n, np.int64)
    for i in range(n):
        ix = int(np.floor((points[i, 0] - origin[0]) / cell))
        iy = int(np.floor((points[i, 1] - origin[1]) / cell))
        iz = int(np.floor((points[i, 2] - origin[2]) / cell))
        ids[i] = (ix * dims[1] + iy) * dims[2] + iz
    order = np.argsort(ids)
    starts = np.zeros(dims[0] * dims[1] * dims[2] + 1, np.int64)
    for i in range(n):
        starts[ids[i] + 1] += 1
    for c in range(1, starts.shape[0]):
        starts[c] += starts[c - 1]
    return origin, dims, points[order], starts


@njit(cache=True, nogil=True)
def _nearest(origin, dims, cell, points, starts, queries, reach):
    m = queries.shape[0]
    distance = np.empty(m)
    partner = np.empty((m, 3))
    c = np.empty(3, np.int64)
    for q in range(m):
        # the query's cell, and how far it is from that cell's nearest face: the points outside
        # the cube of rings 0..r are at least r cells and this margin away
        margin = np.inf
        for a in range(3):
            f = (queries[q, a] - origin[a]) / cell
            c[a] = int(np.floor(f))
            inside = (f - c[a]) * cell
            margin = min(margin, inside, cell - inside)
        # rings that hold cells of the grid: from the first that reaches it to the farthest
        first, last = 0, 0
        for a in range(3):
            first = max(first, -c[a], c[a] - (dims[a] - 1))
            last = max(last, c[a], dims[a] - 1 - c[a])
        best, pick = np.inf, -1
        for r in range(first, last + 1):
            if r > 0:
                bound = (r - 1) * cell + margin
                if bound * bound >= best or bound > reach:
                    break  # nothing in this ring or beyond can be nearer, or within reach
            lo0, hi0 = max(c[0] - r, 0), min(c[0] + r, dims[0] - 1)
            lo1, hi1 = max(c[1] - r, 0), min(c[1] + r, dims[1] - 1)
            lo2, hi2 = max(c[2] - r, 0), min(c[2] + r, dims[2] - 1)
            for x in range(lo0, hi0 + 1):
                for y in range(lo1, hi1 + 1):
                    row = (x * dims[1] + y) * dims[2]
                    # only the ring's shell: off its x and y faces, only its two z faces
                    face = r == 0 or abs(x - c[0]) == r or abs(y - c[1]) == r
                    z = lo2 if face else c[2] - r
                    while z <= hi2:
                        if z >= lo2:
                            for i in range(starts[row + z], starts[row + z + 1]):
                                d2 = ((points[i, 0] - queries[q, 0]) ** 2
                                      + (points[i, 1] - queries[q, 1]) ** 2
                                      + (points[i, 2] - queries[q, 2]) ** 2)
                                if d2 < best:
                                    best, pick = d2, i
                        z += 1 if face else 2 * r
        d = np.sqrt(best)
        if pick < 0 or d > reach:
            distance[q] = reach
            partner[q] = queries[q]
        else:
            distance[q] = d
            partner[q] = points[pick]
    return distance, partner


@njit(cache=True, nogil=True)
def kmeans(points, centres, n_iter):
    """Lloyd's k-means of ``points`` (n, 3) from ``centres`` (k, 3), updated in place; a centre
    left without points restarts at a point of the cloud, spread over it deterministically."""
    n, k = points.shape[0], centres.shape[0]
    label = np.empty(n, np.int64)
    for _ in range(n_iter):
        for i in range(n):
            best, pick = np.inf, 0
            for j in range(k):
                d2 = ((points[i, 0] - centres[j, 0]) ** 2 + (points[i, 1] - centres[j, 1]) ** 2
                      + (points[i, 2] - centres[j, 2]) ** 2)
                if d2 < best:
                    best, pick = d2, j
            label[i] = pick
        sums = np.zeros((k, 3))
        counts = np.zeros(k, np.int64)
        for i in range(n):
            counts[label[i]] += 1
            for a in range(3):
                sums[label[i], a] += points[i, a]
        empty = 0
        for j in range(k):
            if counts[j] == 0:
                empty += 1
        e = 0
        for j in range(k):
            if counts[j] > 0:
                for a in range(3):
                    centres[j, a] = sums[j, a] / counts[j]
            else:
                # as np.linspace(0, n - 1, empty).astype(int)
                at = 0 if empty == 1 else int(e * (n - 1) / (empty - 1))
                centres[j] = points[at]
                e += 1
    return centres


@njit(cache=True, nogil=True)
def off_tubes(points, stride, segments, radii, zone):
    """The share of every ``stride``-th of ``points`` (n, 3), robot frame, outside the base
    zone (radius, bottom, top; a radius of 0 for none) that lies farther from its nearest
    segment than twice that segment's radius. ``segments`` (s, 2, 3) are the segments' end
    points, ``radii`` (s,) their radii; "nearest" is in units of the radius. 0 for no such
    point."""
    counted = beyond = 0
    for i in range(0, points.shape[0], stride):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if x * x + y * y < zone[0] * zone[0] and zone[1] < z < zone[2]:
            continue
        best = np.inf
        for s in range(segments.shape[0]):
            a, b = segments[s, 0], segments[s, 1]
            ax, ay, az = b[0] - a[0], b[1] - a[1], b[2] - a[2]
            rx, ry, rz = x - a[0], y - a[1], z - a[2]
            length2 = ax * ax + ay * ay + az * az
            along = 0.0 if length2 == 0.0 else min(max((rx * ax + ry * ay + rz * az) / length2,
                                                       0.0), 1.0)
            ox, oy, oz = rx - along * ax, ry - along * ay, rz - along * az
            best = min(best, (ox * ox + oy * oy + oz * oz) / (radii[s] * radii[s]))
        counted += 1
        beyond += best > 4.0
    return beyond / counted if counted else 0.0


@njit(cache=True, nogil=True)
def occupied_voxels(points, origin, scale, size):
    """The distinct voxels (m, 3) int64 that ``points`` (n, 3) fall in, cells of 1 / ``scale``
    from ``origin`` with ``size`` (3,) cells per axis, in x, y, z order; points outside are
    dropped (``VoxelGrid.voxels_from_cloud``)."""
    keys = np.empty(points.shape[0], np.int64)
    m = 0
    for i in range(points.shape[0]):
        x = np.int64(np.floor((points[i, 0] - origin[0]) * scale))
        y = np.int64(np.floor((points[i, 1] - origin[1]) * scale))
        z = np.int64(np.floor((points[i, 2] - origin[2]) * scale))
        if 0 <= x < size[0] and 0 <= y < size[1] and 0 <= z < size[2]:
            keys[m] = (x * size[1] + y) * size[2] + z
            m += 1
    keys = np.sort(keys[:m])
    out = np.empty((m, 3), np.int64)
    k = 0
    for i in range(m):
        if i == 0 or keys[i] != keys[i - 1]:
            out[k, 0] = keys[i] // (size[1] * size[2])
            out[k, 1] = keys[i] // size[2] % size[1]
            out[k, 2] = keys[i] % size[2]
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def spacing(points, stride=5):
    """The median distance (metres) from every ``stride``-th of ``points`` (n, 3) to its nearest
    other point: how finely the cloud samples the arm's surface."""
    n = points.shape[0]
    if n < 2:
        return np.inf
    queries = np.arange(0, n, stride)
    nearest = np.empty(queries.shape[0])
    for k in range(queries.shape[0]):
        i = queries[k]
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        best = np.inf
        for j in range(n):
            d2 = (points[j, 0] - x) ** 2 + (points[j, 1] - y) ** 2 + (points[j, 2] - z) ** 2
            if j != i and d2 < best:
                best = d2
        nearest[k] = np.sqrt(best)
    return np.median(nearest)


@njit(cache=True, nogil=True, inline="always")
def _hidden(point, cloud, viewpoints, width):
    """Whether ``point`` (3,) lies behind the cloud (n, 3) from every one of the ``viewpoints``
    (v, 3): some cloud point within ``width`` of its line of sight, and nearer the camera by
    more than ``width``."""
    w2 = width * width
    for v in range(viewpoints.shape[0]):
        ox, oy, oz = viewpoints[v, 0], viewpoints[v, 1], viewpoints[v, 2]
        ux, uy, uz = point[0] - ox, point[1] - oy, point[2] - oz
        far = np.sqrt(ux * ux + uy * uy + uz * uz)
        inv = 1.0 / max(far, 1e-12)
        ux, uy, uz = ux * inv, uy * inv, uz * inv
        limit = far - width
        blocked = False
        for j in range(cloud.shape[0]):
            qx, qy, qz = cloud[j, 0] - ox, cloud[j, 1] - oy, cloud[j, 2] - oz
            along = qx * ux + qy * uy + qz * uz
            if along < limit and qx * qx + qy * qy + qz * qz - along * along < w2:
                blocked = True
                break
        if not blocked:
            return False
    return True


@njit(cache=True, nogil=True)
def hidden(points, cloud, viewpoints, width):
    """Which of ``points`` (m, 3) lie behind the ``cloud`` from every viewpoint (:func:`_hidden`)."""
    out = np.zeros(points.shape[0], np.bool_)
    for i in range(points.shape[0]):
        out[i] = _hidden(points[i], cloud, viewpoints, width)
    return out


@njit(cache=True, nogil=True)
def learned_residuals(angles, dims, weights, centres, radius, grids, fit_cloud, fit_link,
                      samples, cells, viewpoints, zone, scale, seen_weight, fit_weight, elbow,
                      width, outlier):
    """All of a learned-shape fit's residuals at ``angles`` and their Jacobian, in one call (the
    fit evaluates them some fifty times a frame, and each Python step between the kernels costs
    as much as a kernel): the graph points' hinge beyond their ``radius`` of the ``centres``
    (:func:`graph_terms`), the surface samples' saturated gaps to the cloud (:func:`seen_terms`,
    weighed by ``seen_weight``), the fit points' signed distances to their links' surfaces
    (:func:`fit_point_terms`, weighed by ``fit_weight``), and the elbow's limit.

    ``grids`` is the shape's (flat, starts, shapes, origins, voxel); ``samples`` its (points,
    normals, links); ``cells`` a :class:`CellGrid`'s (origin, dims, cell, points, starts);
    ``elbow`` (low, high), radians; ``scale`` < 0: the gaps do not saturate. With ``width`` > 0,
    a graph point hidden behind the fit points (:func:`_hidden`, from every viewpoint) is not
    scored. With ``outlier`` > 0 the fit points' distances saturate as the gaps do, at that
    scale.
    """
    key, dkey, frames, omega, offset = arm_motion(angles, dims)
    to_graph, j_graph, graph = graph_terms(weights, key, dkey, centres, radius, True)
    if width > 0:
        # a graph point far from every centre because the cloud hides it is no sign of a link
        # laid where there is nothing; one in plain view is
        for i in range(to_graph.shape[0]):
            if to_graph[i] > 0 and _hidden(graph[i], fit_cloud, viewpoints, width):
                to_graph[i] = 0.0
                j_graph[i] = 0.0
    posed, seen = posed_samples(samples[0], samples[1], samples[2], frames, viewpoints, zone)
    m = posed.shape[0]
    gap, j_gap = np.zeros(m), np.zeros((m, 3))
    picked = np.flatnonzero(seen)
    if picked.shape[0] > 0:
        # past four scales a gap's pull has saturated (tanh(4) = 0.9993): the search for a
        # partner stops there
        reach = np.inf if scale < 0 else 4.0 * scale
        queries = posed[picked]
        distance, partner = _nearest(cells[0], cells[1], cells[2], cells[3], cells[4], queries,
                                     reach)
        g, jg = seen_terms(queries, samples[2][picked], partner, distance, omega, offset, scale)
        for k in range(picked.shape[0]):
            gap[picked[k]] = g[k]
            j_gap[picked[k]] = jg[k]
    d, j_points = fit_point_terms(grids[0], grids[1], grids[2], grids[3], grids[4], fit_cloud,
                                  fit_link, frames, omega, offset)
    if outlier > 0:
        for i in range(d.shape[0]):
            d[i], slope = _saturate(d[i], outlier)
            for j in range(3):
                j_points[i, j] *= slope
    a, b, c = to_graph.shape[0], m, d.shape[0]
    residuals = np.empty(a + b + c + 1)
    jac = np.zeros((a + b + c + 1, 3))
    residuals[:a], jac[:a] = to_graph, j_graph
    residuals[a:a + b], jac[a:a + b] = seen_weight * gap, seen_weight * j_gap
    residuals[a + b:a + b + c] = fit_weight * d
    jac[a + b:a + b + c] = fit_weight * j_points
    bend = np.pi - angles[1] - angles[2]
    residuals[-1] = 10.0 * (max(elbow[0] - bend, 0.0) + max(bend - elbow[1], 0.0))
    slope = 10.0 if elbow[0] > bend else (-10.0 if bend > elbow[1] else 0.0)
    jac[-1, 1], jac[-1, 2] = slope, slope
    return residuals, jac


@njit(cache=True, nogil=True)
def coarse_best(centres, segments, radii, cap, k):
    """The ``k`` states of a grid that score best in the coarse search, best first (k,).

    A state's score is the mean over the centres (n, 3) of the gap between a centre's distance to
    its nearest segment and that segment's radius, each gap capped at ``cap``; ``segments``
    (g, s, 2, 3) are each state's segments' ends, ``radii`` (s,) their radii. Ties go to the
    first segment and to the earlier state (a stable sort's order). A state is dropped as soon as
    its running sum passes the k-th best whole sum, which most states of a grid over the joint
    space do within a few centres.
    """
    g, s, n = segments.shape[0], segments.shape[1], centres.shape[0]
    best = np.full(k, np.inf)
    index = np.zeros(k, np.int64)
    for state in range(g):
        total = 0.0
        for i in range(n):
            nearest, pick = np.inf, 0
            for j in range(s):
                ax, ay, az = segments[state, j, 0, 0], segments[state, j, 0, 1], \
                    segments[state, j, 0, 2]
                bx, by, bz = segments[state, j, 1, 0] - ax, segments[state, j, 1, 1] - ay, \
                    segments[state, j, 1, 2] - az
                rx, ry, rz = centres[i, 0] - ax, centres[i, 1] - ay, centres[i, 2] - az
                t = min(max((rx * bx + ry * by + rz * bz) / (bx * bx + by * by + bz * bz), 0.0),
                        1.0)
                dx, dy, dz = rx - t * bx, ry - t * by, rz - t * bz
                d = np.sqrt(dx * dx + dy * dy + dz * dz)
                if d < nearest:
                    nearest, pick = d, j
            total += min(abs(nearest - radii[pick]), cap)
            if total > best[k - 1]:
                break
        if total < best[k - 1]:
            at = k - 1
            while at > 0 and total < best[at - 1]:
                best[at], index[at] = best[at - 1], index[at - 1]
                at -= 1
            best[at], index[at] = total, state
    return index[np.isfinite(best)]


@njit(cache=True, nogil=True)
def soft_l1_normal(residuals, jac, f_scale):
    """The soft-L1 cost 0.5 f² Σ ρ(r²/f²) of residuals (m,) with their Jacobian (m, 3), and the
    reweighted normal equations: J^T W J (3, 3) and J^T W r (3,), W = ρ'(r²/f²)."""
    cost = 0.0
    hessian = np.zeros((3, 3))
    gradient = np.zeros(3)
    for i in range(residuals.shape[0]):
        z1 = 1.0 + (residuals[i] / f_scale) ** 2
        root = np.sqrt(z1)
        cost += root - 1.0
        w = 1.0 / root
        for a in range(3):
            wa = w * jac[i, a]
            gradient[a] += wa * residuals[i]
            for b in range(3):
                hessian[a, b] += wa * jac[i, b]
    return f_scale ** 2 * cost, hessian, gradient


@njit(cache=True, nogil=True)
def damped_step(hessian, gradient, damping):
    """The Levenberg-Marquardt step (3,): (H + damping diag(H)) step = -gradient."""
    a = hessian.copy()
    for i in range(3):
        a[i, i] += damping * hessian[i, i] + 1e-12
    return np.linalg.solve(a, -gradient)


@njit(cache=True, nogil=True)
def nearest_segment(points, starts, ends):
    """For each point (n, 3): the distance to the nearest of the segments ``starts``-``ends``
    (s, 3), which one (the first of equals), and where along it, 0 to 1.
    :func:`o3dtrack.arm.model.distance_to_segments` for one state, without its (n, s, 3)
    temporaries."""
    n, s = points.shape[0], starts.shape[0]
    distance, along = np.empty(n), np.empty(n)
    which = np.empty(n, np.int64)
    ab = ends - starts
    length2 = np.empty(s)
    for k in range(s):
        length2[k] = ab[k, 0] * ab[k, 0] + ab[k, 1] * ab[k, 1] + ab[k, 2] * ab[k, 2]
    for i in range(n):
        best, best_k, best_t = np.inf, 0, 0.0
        for k in range(s):
            r0 = points[i, 0] - starts[k, 0]
            r1 = points[i, 1] - starts[k, 1]
            r2 = points[i, 2] - starts[k, 2]
            t = min(max((r0 * ab[k, 0] + r1 * ab[k, 1] + r2 * ab[k, 2]) / length2[k], 0.0), 1.0)
            e0, e1, e2 = r0 - t * ab[k, 0], r1 - t * ab[k, 1], r2 - t * ab[k, 2]
            d = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            if d < best:
                best, best_k, best_t = d, k, t
        distance[i], which[i], along[i] = best, best_k, best_t
    return distance, which, along


@njit(cache=True, nogil=True)
def ray_columns(local, ray, centre, normal, idx, found, min_incidence, half_length):
    """Of each point's candidate columns (``idx`` (n, k), ``found`` where the KD-tree had one),
    the one whose axis the point's ray passes nearest: its index (n,; 0 where none is met),
    that squared lateral distance (n,; inf where no candidate is met at a steep enough angle
    within the column's length) and where the ray meets its surface (n, 3; the point itself
    where none is met).
    The inner pass of :func:`o3dtrack.vision.refine._column_rows`."""
    n, k = idx.shape
    best_col = np.empty(n, np.int64)
    best_lat = np.empty(n)
    near = np.empty((n, 3))
    for i in range(n):
        lat_i, col_i = np.inf, 0
        h0, h1, h2 = local[i, 0], local[i, 1], local[i, 2]
        for j in range(k):
            if not found[i, j]:
                continue
            c = idx[i, j]
            r0, r1, r2 = local[i, 0] - centre[c, 0], local[i, 1] - centre[c, 1], \
                local[i, 2] - centre[c, 2]
            height = r0 * normal[c, 0] + r1 * normal[c, 1] + r2 * normal[c, 2]
            cos = ray[i, 0] * normal[c, 0] + ray[i, 1] * normal[c, 1] + ray[i, 2] * normal[c, 2]
            if not (cos > min_incidence and abs(height) < half_length):
                continue
            s = height / cos
            e0, e1, e2 = r0 - s * ray[i, 0], r1 - s * ray[i, 1], r2 - s * ray[i, 2]
            lateral = e0 * e0 + e1 * e1 + e2 * e2
            if lateral < lat_i:
                lat_i, col_i = lateral, c
                h0, h1, h2 = centre[c, 0] + e0, centre[c, 1] + e1, centre[c, 2] + e2
        best_col[i], best_lat[i] = col_i, lat_i
        near[i, 0], near[i, 1], near[i, 2] = h0, h1, h2
    return best_col, best_lat, near
