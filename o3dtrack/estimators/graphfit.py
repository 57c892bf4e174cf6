"""Graph fitting (paper section 2.2): the arm's skeleton graph laid into the cloud.

The cloud (robot frame) is reduced by k-means to ``n_kmeans`` centres. The graph is the skeleton's
nodes plus ``n_graph`` points spaced along each edge, posed by the three joint angles through the
kinematics, so every fit is a valid arm. Closeness is two-sided, as in the paper's Fig. 6: from
each graph point to its nearest centre, and from each centre to the nearest link, each less that
link's tube radius (the camera sees the surface, not the axis). The angles are found by robust
least squares within the joint limits, warm-started from the previous frame (with a learned
shape, where the previous frames' fits say the arm is going: the last pose moved on by the
frame-to-frame changes averaged; a moving arm's next pose is nearer that than the last pose, so
fewer steps are needed and fewer fits are left short of the minimum); with no previous frame, or
after a poor fit, a coarse search over the whole joint space starts it.

:func:`fit_run` fits a run's clouds one after another; :func:`unexplained` is the share of a
cloud that lies off the arm where an estimate puts it (the safety monitor's occlusion test).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from o3dtrack.arm import kernels
from o3dtrack.arm.kernels import off_tubes
from o3dtrack.arm.model import KEY_POINTS, distance_to_segments

#: The links as segments between key points (``o3dtrack.arm.model.KEY_POINTS``): the moving ones first,
#: lower arm P1-P2, forearm P2-P3, and the end effector as it is built, forward from the wrist P3
#: to its corner then down to the tool P4 (not the straight P3-P4 edge, which runs through air);
#: last the base P0-P1, which does not move (background subtraction removes it, and the block
#: turning on it is left out of the cloud by ``GraphFitter.link_points``).
SEGMENT_ENDS = np.array([[1, 2], [2, 3], [3, 4], [4, 5], [0, 1]])
#: The skeleton edge (``o3dtrack.arm.model.EDGES``) whose tube radius each moving segment takes.
SEGMENT_EDGE = np.array([1, 2, 3, 3])
_MOVING = len(SEGMENT_EDGE)
#: Cell edge (metres) of the grid that finds each surface sample's nearest cloud point: a few cells
#: across the reach the search needs (four seen scales, about 4 cm); smaller cells leave far
#: samples many rings to search, larger ones many points a cell. It sets the speed, not the result.
CELL = 0.015


#: Iterations each coarse-search start gets before the best of them (and the warm fit) goes on to
#: the full solve: the starts differ by whole basins, which a few steps already tell apart, and
#: three full solves would make a restart cost two camera frames.
SCREEN_ITER = 12
# The least damping after a step that raised the cost. The damping scales the normal matrix's
# diagonal, so below about 1 the retried step is nearly the rejected one again, and from the
# tiny damping that a run of good steps leaves, ten-fold rises take a dozen evaluations to bite.
REJECTED_DAMPING = 1.0
# How much longer than the Gauss-Newton step the next trial goes once two accepted steps in a row
# point the same way. On the learned surface, where the warm start is far from the minimum (fast
# motion), the fit walks down a long valley in steps of a few tenths of a degree, each pointing
# nearly the way the last did: the local model is stiffer than the valley. A longer trial that
# raises the cost falls back to the plain step.
STEP_GROWTH = 2.0
#: Evaluations the last solve with the outliers' pull saturated gets (``GraphFitter``'s
#: ``outlier_scale``): it starts at the converged fit, which the outliers' pull moves in a few
#: steps (some four evaluations), so this leaves a margin.
OUTLIER_ITER = 10
#: Samples of each link's learned surface that the fit scores against the cloud
#: (``train graph --surface-samples``). The samples stand in for the whole surface, and which of
#: them face the camera changes as the arm turns, so few leave an error that follows the pose
#: from frame to frame, which the Kalman filter cannot average out. More samples err less, for a
#: few milliseconds more a frame, but they lower the training run's mean error faster than the
#: tail of a normal run's divergence, and the monitor's default thresholds, a multiple of that
#: mean error, would then alarm on normal runs. This count keeps those thresholds clear of the
#: tail.
SURFACE_SAMPLES = 64
#: Samples of each link that :meth:`GraphFitter.surface_gap` takes the median gap of: a median
#: needs no more to be placed, and every fit is judged by it, some of them several times.
GAP_SAMPLES = 64


def moving_segments(arm, angles):
    """Segment end points (..., 4, 2, 3), metres, of the moving links at ``angles`` (..., 3)."""
    return arm.key_points(angles)[..., SEGMENT_ENDS[:_MOVING], :]


@dataclass
class GraphFit:
    """One frame's fit.

    Attributes
    ----------
    angles : ndarray, shape (3,), radians
    residual : float, metres
        Robust spread (scaled median absolute value) of the two-sided closeness residuals.
    centres : ndarray, shape (n_kmeans, 3)
    restarted : bool
        True when the fit started from the coarse search, not the previous frame.
    """

    angles: np.ndarray
    residual: float
    centres: np.ndarray
    restarted: bool


def kmeans(points, centres, n_iter=5):
    """Lloyd's k-means from initial ``centres`` (k, 3).

    A centre left without points (the arm moved away from it since the previous frame) restarts at
    a point of the cloud, so no centre stays where the arm no longer is.
    """
    return kernels.kmeans(np.ascontiguousarray(points, float), np.array(centres, dtype=float), n_iter)


class GraphFitter:
    """Fit the arm's skeleton graph to clouds frame after frame.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    n_kmeans : int
        Centres the cloud is reduced to (the paper: 20, 40, 60).
    n_graph : int
        Points added along each edge (the paper: 3 to 6).
    f_scale : float, metres
        Scale of the robust (soft L1) loss.
    restart_residual : float, metres
        A warm-started fit worse than this is redone from the coarse search (with a learned
        shape: its :meth:`surface_gap`).
    kmeans_iter : int
        Lloyd iterations per frame (warm-started, so few are needed).
    max_points : int
        The k-means runs on at most this many points, an even spread of the cloud (its centres
        are means of dozens of points each, so a subset places them as well, and faster).
    seed : int
        Seeds the first k-means initialisation.
    shape : o3dtrack.arm.shape.ArmShape, optional
        The arm's learned surface. With it, the centres-to-links term gives way to the cloud's
        points scored by their signed distance to the posed surface, and a graph point's
        distance to its nearest centre counts only beyond ``graph_radii``, and only where the
        cloud does not hide it from the camera (a camera behind the arm sees no forearm when
        the arm points away; the points nearer the camera along a graph point's line of sight,
        within the cloud's spacing, tell that the forearm is hidden, not missing).
    graph_radii : ndarray, optional
        With ``shape``: the farthest each graph point was from its nearest centre at the true
        pose in training (a high quantile of :meth:`graph_centre_distances`).
    fit_points : int
        With ``shape``: points of the cloud scored against the surface, an even spread.
    surface_samples : int
        With ``shape``: samples of each link's surface scored by their distance to the cloud
        (those facing the camera).
    viewpoint : ndarray, shape (3,) or (k, 3), robot frame
        With ``shape``: the camera's position, or the positions of the cameras whose clouds are
        fused (a surface sample facing any of them can have points).
    seen_scale : float, metres, optional
        With ``shape``: beyond about this distance a surface sample's gap to the cloud stops
        pulling (its residual saturates). A sample that faces the camera may still be hidden,
        by another link or out of the cloud, and a hidden sample's pull, growing with its gap,
        would drag the arm toward the points that are seen.
    outlier_scale : float, metres, optional
        With ``shape``: a point of the cloud farther than this from the converged fit's surface
        is taken for something other than the arm (a shadow the mask let in, clutter, a cable),
        and a last few steps are taken with every point's pull saturating at this distance.
        At the true pose a few percent of a cloud's points can lie that far off the arm, some
        over half a metre, and under the linear tail of the soft L1 loss those few
        outweigh the hundreds on it. The fit gets there with the linear pull first: a fit lost
        by tens of millimetres is drawn back by the points of the arm it left, which a
        saturated pull no longer reaches.
    """

    def __init__(self, arm, *, n_kmeans=40, n_graph=4, f_scale=0.004, restart_residual=0.008,
                 kmeans_iter=3, max_points=1500, seed=0, shape=None, graph_radii=None,
                 fit_points=300, surface_samples=SURFACE_SAMPLES, viewpoint=None, seen_scale=None,
                 outlier_scale=None):
        self.arm = arm
        self._dims = kernels.arm_dimensions(arm)
        self.n_kmeans = n_kmeans
        self.n_graph = n_graph
        self.f_scale = f_scale
        self.restart_residual = restart_residual
        self.kmeans_iter = kmeans_iter
        self.max_points = max_points
        self.seed = seed
        self.shape, self.fit_points = shape, fit_points
        self.seen_scale, self.outlier_scale = seen_scale, outlier_scale
        self._outlier = -1.0
        if shape is not None:
            if viewpoint is None:
                raise ValueError("a fitter with a learned shape needs the camera's position")
            self.viewpoint = np.asarray(viewpoint, float).reshape(-1, 3)
            self._samples = _contiguous(shape.samples(surface_samples))
            self._gap_samples = self._samples if surface_samples <= GAP_SAMPLES else \
                _contiguous(shape.samples(GAP_SAMPLES))
            zone = arm.base_zone()
            self._zone = np.zeros(3) if zone is None else np.asarray(zone, float)
            self._seen_weight = np.sqrt(self.n_kmeans / len(self._samples[0]))
        # graph points: each segment's end points and n_graph points along it
        n_seg = len(SEGMENT_EDGE)
        self._along = np.linspace(0, 1, n_graph + 2)
        self._segment_radius = arm.link_radii[SEGMENT_EDGE]
        # the shoulder end of the lower arm sits in the turret, whose points are left out: so
        # is that graph point
        self._use = np.ones(n_seg * (n_graph + 2), bool)
        self._use[0] = False
        self._radius = np.repeat(self._segment_radius, n_graph + 2)[self._use]
        if graph_radii is not None:
            graph_radii = np.asarray(graph_radii, float)
            if graph_radii.shape != self._radius.shape:
                raise ValueError(f"Expected {len(self._radius)} graph radii, got {graph_radii.shape}")
            self._radius = graph_radii
        weights = np.zeros((n_seg, n_graph + 2, len(KEY_POINTS)))
        for k, (i, j) in enumerate(SEGMENT_ENDS[:n_seg]):
            weights[k, :, i] = 1 - self._along
            weights[k, :, j] += self._along
        self._graph_weights = weights.reshape(-1, len(KEY_POINTS))[self._use]
        # centres may also lie on the turret and base around P0-P1
        self._centre_radius = np.concatenate([self._segment_radius, arm.link_radii[:1]])
        lower, upper = arm.limits[:, 0], arm.limits[:, 1]
        self._bounds = (lower, upper)
        self._elbow = (float(arm.elbow_limits[0]), float(arm.elbow_limits[1]))
        grid = np.stack(np.meshgrid(np.radians(np.arange(0, 181, 6.0)),
                                    np.linspace(lower[1], upper[1], 12),
                                    np.linspace(lower[2], upper[2], 11), indexing="ij"), -1)
        grid = grid.reshape(-1, 3)
        grid = np.clip(grid, lower, upper)
        self._grid = grid[arm.within_limits(grid)]
        self._grid_segments = np.ascontiguousarray(arm.key_points(self._grid)[:, SEGMENT_ENDS])
        self.reset()

    def reset(self):
        """Forget the previous frame (the next fit starts from the coarse search)."""
        self._previous = self._velocity = None
        self._centres = None

    # ------------------------------------------------------------------ geometry
    def graph_points(self, angles):
        """The graph's points (g, 3) at ``angles``, robot frame."""
        return self._graph_weights @ self.arm.key_points(angles)

    def graph_centre_distances(self, angles, centres):
        """Each graph point's distance (g,) to its nearest centre at ``angles``."""
        graph = self.graph_points(angles)
        return np.sqrt(((graph[:, None] - centres[None]) ** 2).sum(-1).min(axis=1))

    def _evaluate(self, angles, centres):
        """Closeness residuals (m,) and their Jacobian (m, 3) at ``angles``.

        The Jacobian is exact: a residual is a distance between a point and its nearest partner,
        and the partner's choice (nearest centre, nearest link and where along it, nearest learned
        link surface) does not change to first order.
        """
        if self.shape is not None:
            # the graph guards against a link laid where the cloud has nothing: a graph point
            # counts once it is farther from every centre than it ever was at the true pose in
            # training (any pull short of that would bias it) and in plain view of the camera
            # (behind the cloud, nothing could be seen of it); the points and the surface
            # samples score the arm's learned surface against the cloud, both ways (a link
            # could slide along its own points under the points' side alone)
            cells = self._cells
            return kernels.learned_residuals(
                angles, self._dims, self._graph_weights, centres, self._radius,
                self.shape.grid_arrays(), self._fit_cloud, self._fit_link, self._samples,
                (cells.origin, cells.dims, cells.cell, cells.points, cells.starts),
                self.viewpoint, self._zone, -1.0 if self.seen_scale is None else self.seen_scale,
                self._seen_weight, self._fit_weight, self._elbow, self._sight, self._outlier)
        key, dkey, frames, omega, offset = kernels.arm_motion(angles, self._dims)
        to_cloud, j_cloud, _ = kernels.graph_terms(self._graph_weights, key, dkey, centres,
                                                   self._radius, False)

        seg = key[SEGMENT_ENDS]  # (5, 2, 3)
        dseg = dkey[SEGMENT_ENDS]  # (5, 2, 3, 3)
        dist, which, t = distance_to_segments(centres, seg)
        to_graph = dist - self._centre_radius[which]
        a, b = seg[which, 0], seg[which, 1]
        closest = a + t[:, None] * (b - a)
        unit = (centres - closest) / np.maximum(dist, 1e-12)[:, None]
        dclosest = (1 - t)[:, None, None] * dseg[which, 0] + t[:, None, None] * dseg[which, 1]
        j_graph = -np.einsum("cj,cjp->cp", unit, dclosest)
        return self._with_limit(angles, to_cloud, j_cloud, to_graph, j_graph)

    def _link_frames(self, angles):
        """``ArmModel.link_frames`` of one pose (3,), from the compiled kinematics (the same
        frames; a test checks them), a few times a frame without NumPy's per-call overheads."""
        return kernels.arm_motion(angles, self._dims)[2]

    def _posed_samples(self, frames, samples):
        """The learned surface's ``samples`` posed by the link ``frames`` (robot frame), and
        which of them face a camera and can have points (those in the base zone cannot: its
        points are left out of every frame, :meth:`link_points`)."""
        q, normals, which = samples
        return kernels.posed_samples(q, normals, which, frames, self.viewpoint, self._zone)

    def _with_limit(self, angles, to_cloud, j_cloud, to_graph, j_graph):
        elbow = np.pi - angles[1] - angles[2]
        low, high = self.arm.elbow_limits
        limit = 10.0 * (max(low - elbow, 0.0) + max(elbow - high, 0.0))
        j_limit = np.zeros((1, 3))
        j_limit[0, 1:] = 10.0 * (float(low > elbow) - float(elbow > high))
        return (np.concatenate([to_cloud, to_graph, [limit]]),
                np.concatenate([j_cloud, j_graph, j_limit]))

    def _coarse_start(self, centres):
        """The grid states whose links lie closest to the centres (centres-to-links term)."""
        return self._grid[kernels.coarse_best(np.ascontiguousarray(centres, float),
                                              self._grid_segments, self._centre_radius, 0.05, 3)]

    # ------------------------------------------------------------------ fit
    def link_points(self, points):
        """The points the graph is fitted to (``ArmModel.link_points``)."""
        return self.arm.link_points(points)

    def centres(self, points):
        """The k-means centres of a frame's cloud as the tracker fits it (:meth:`link_points`,
        then :meth:`reduce`), or None when fewer than 2 ``n_kmeans`` points are left."""
        points = self.link_points(points)
        return self.reduce(points) if len(points) >= 2 * self.n_kmeans else None

    def fit_cloud(self, points):
        """Fit one frame's whole arm cloud (robot frame): :meth:`link_points`, k-means, fit;
        None when too few points are left."""
        points = self.link_points(points)
        if len(points) < 2 * self.n_kmeans:
            return None
        return self.fit_centres(self.reduce(points), points)

    def reduce(self, points):
        """k-means centres of the cloud, warm-started from the previous frame's."""
        if len(points) < self.n_kmeans:
            raise ValueError(f"Expected at least {self.n_kmeans} points, got {len(points)}")
        if len(points) > self.max_points:
            points = points[np.linspace(0, len(points) - 1, self.max_points).astype(int)]
        if self._centres is None:
            rng = np.random.default_rng(self.seed)
            init = points[rng.choice(len(points), self.n_kmeans, replace=False)]
        else:
            init = self._centres
        return kmeans(points, init, self.kmeans_iter)

    def _solve(self, start, centres, max_iter):
        start = np.clip(start, self._bounds[0] + 1e-9, self._bounds[1] - 1e-9)
        if self.shape is not None:
            self._fit_link = self.shape.nearest_link(self._fit_cloud, self._link_frames(start))
        return robust_least_squares(lambda x: self._evaluate(x, centres), start, self._bounds,
                                    self.f_scale, max_iter)

    def fit(self, points):
        """Fit one frame's arm cloud.

        Parameters
        ----------
        points : ndarray, shape (n, 3), metres, robot frame
            From :meth:`link_points`.

        Returns
        -------
        GraphFit
        """
        return self.fit_centres(self.reduce(points), points)

    def set_points(self, points):
        """With a learned shape: the frame's points (:meth:`link_points`) the next fits score."""
        points = np.asarray(points, float)
        pick = np.linspace(0, len(points) - 1, min(self.fit_points, len(points))).astype(int)
        self._fit_cloud = points[pick]
        spread = np.linspace(0, len(points) - 1, min(self.max_points, len(points))).astype(int)
        self._cells = kernels.CellGrid(points[spread], CELL)
        # each side weighs as much as the centres' term of the plain fit
        self._fit_weight = np.sqrt(self.n_kmeans / len(pick))
        # what lies behind these points, seen from the camera, is hidden: within their spacing
        # of a line of sight, a surface the cloud samples this finely stops it
        self._sight = kernels.spacing(self._fit_cloud)

    def surface_gap(self, angles):
        """With a learned shape: the median distance from the surface samples facing the camera
        to the frame's points (:meth:`set_points`), metres, leaving out those the points hide
        from it; a fit's measure of whether the arm is where the cloud is (the
        points-to-surface side can be small with the arm slid off)."""
        s, seen = self._posed_samples(self._link_frames(np.asarray(angles, float)),
                                      self._gap_samples)
        if not seen.any():
            return np.inf
        s = s[seen]
        gaps = self._cells.nearest(s)[0]
        # a sample far from every point because the points hide it from the camera (another
        # link in front) tells nothing of where the arm is
        far = np.flatnonzero(gaps > self._sight)
        gaps = np.delete(gaps, far[kernels.hidden(s[far], self._fit_cloud, self.viewpoint,
                                                   self._sight)])
        return float(np.median(gaps)) if len(gaps) else np.inf

    def fit_centres(self, centres, points=None):
        """Fit the graph to a frame's k-means centres (from :meth:`reduce`); with a learned
        shape, also to an even spread of the frame's points (:meth:`link_points`)."""
        if self.shape is not None:
            if points is None:
                raise ValueError("a fitter with a learned shape needs the frame's points")
            self.set_points(points)
        best, restarted, quality = None, False, None
        if self._previous is not None:
            start = self._previous if self._velocity is None else self._previous + self._velocity
            best = self._solve(start, centres, 30)
            quality = self._quality(best)
        if best is None or quality > self.restart_residual:
            restarted = True
            warm = best
            for start in self._coarse_start(centres):
                sol = self._solve(start, centres, SCREEN_ITER)
                sol_quality = self._quality(sol)
                # with a learned shape the candidates are judged by the surface's gap to the
                # cloud, which tells a link slid along its points (the cost barely does)
                better = best is None or (sol_quality < quality if self.shape is not None
                                          else sol.cost < best.cost)
                if better:
                    best, quality = sol, sol_quality
            if best is not warm:
                best = self._solve(best.x, centres, 60 - SCREEN_ITER)
                quality = self._quality(best)
        if self._has_outliers(best):
            self._outlier = self.outlier_scale
            try:
                best = self._solve(best.x, centres, OUTLIER_ITER)
            finally:
                self._outlier = -1.0
            quality = self._quality(best)
        # only with a learned shape does a fit's quality (the surface's gap) tell a fit that
        # slid off the arm, which then restarts; the tubes' residual spread does not, and moving
        # on a lost fit's start by its own changes carries it further off frame after frame
        change = None if (restarted or self._previous is None or self.shape is None) \
            else best.x - self._previous
        if change is not None and self._velocity is not None:
            # the frame-to-frame changes averaged, half weight to the newest: a fit jittering
            # about a lost pose would otherwise throw each next start as far again
            change = 0.5 * (change + self._velocity)
        self._velocity = change
        self._previous, self._centres = best.x, centres
        return GraphFit(best.x.copy(), quality, centres, restarted)

    def _has_outliers(self, sol):
        """Whether a learned-shape solution leaves a fit point farther than ``outlier_scale``
        from its surface (the points' residuals come after the graph's and the samples')."""
        if self.shape is None or self.outlier_scale is None:
            return False
        points = sol.fun[len(self._radius) + len(self._samples[0]):-1]
        return bool(np.abs(points).max() > self._fit_weight * self.outlier_scale)

    def _quality(self, sol):
        """A solution's residual: with a learned shape its :meth:`surface_gap`, else the robust
        spread of its closeness residuals."""
        return self.surface_gap(sol.x) if self.shape is not None else _rms(sol.fun)


def _contiguous(samples):
    """A shape's samples (points, normals, links) as the compiled kernels take them."""
    q, normals, which = samples
    return np.ascontiguousarray(q, float), np.ascontiguousarray(normals, float), which.astype(np.int64)


@dataclass
class Solution:
    """A robust least-squares solution: ``x``, its ``cost`` (0.5 f² Σ ρ(r²/f²), soft L1) and its
    residuals ``fun``."""

    x: np.ndarray
    cost: float
    fun: np.ndarray


def robust_least_squares(evaluate, start, bounds, f_scale, max_iter, *, xtol=1e-4, ftol=1e-4):
    """Minimise the soft-L1 cost of ``evaluate(x) -> (residuals, jacobian)`` within box
    ``bounds`` by Levenberg-Marquardt on the residuals reweighted by the loss's derivative.

    With three unknowns a step is a 3x3 solve, so a general solver's bookkeeping (SciPy's
    ``least_squares`` spends more time on it than on the residuals) is the cost to avoid. The
    weights ρ'(z) = 1/sqrt(1 + z) make a fixed point meet the soft-L1 problem's own stationarity
    condition. A step is clipped to the bounds; a step that raises the cost is retried with ten
    times the damping, and at least ``REJECTED_DAMPING`` (about half its length). ``max_iter``
    bounds the residual evaluations. The iteration stops once a step moves the angles less than
    ``xtol`` (radians; 1e-4 is 0.006°) or lowers the cost by less than ``ftol`` of it, or when a
    step shorter than ``xtol`` raises the cost. After two accepted steps that point the same way
    (a positive dot product), the next trial is ``STEP_GROWTH`` times the step; should it raise
    the cost, the plain step is tried next.
    """
    lower, upper = bounds
    x = np.asarray(start, float)
    r, jac = evaluate(x)
    cost, hessian, gradient = kernels.soft_l1_normal(r, jac, f_scale)
    damping, evaluations = 1e-3, 1
    taken, longer = None, False
    while evaluations < max_iter:
        step = kernels.damped_step(hessian, gradient, damping)
        trial = np.clip(x + (STEP_GROWTH * step if longer else step), lower, upper)
        r_trial, jac_trial = evaluate(trial)
        evaluations += 1
        cost_trial, h_trial, g_trial = kernels.soft_l1_normal(r_trial, jac_trial, f_scale)
        if cost_trial > cost:
            if longer:
                taken, longer = None, False
                continue
            if float(np.abs(trial - x).max()) < xtol:
                break  # even a step this short raises the cost: x is the minimum to within xtol
            damping = max(10.0 * damping, REJECTED_DAMPING)
            if damping > 1e8:
                break
            continue
        moved, gain = float(np.abs(trial - x).max()), cost - cost_trial
        longer = taken is not None and float((trial - x) @ taken) > 0.0
        taken = trial - x
        x, r, cost, hessian, gradient = trial, r_trial, cost_trial, h_trial, g_trial
        damping = max(damping / 10.0, 1e-9)
        if moved < xtol or gain <= ftol * cost:
            break
    return Solution(x, cost, r)


class RunFits(NamedTuple):
    """A run's raw graph fits (:func:`fit_run`)."""

    angles: np.ndarray
    residuals: np.ndarray
    seconds: np.ndarray


def fit_run(fitter, clouds, *, progress=None):
    """Raw graph fits of consecutive clouds (warm-started frame to frame).

    Returns
    -------
    RunFits
        The angles (n, 3), radians, NaN where a cloud had too few points; each fit's residual
        (n,), metres (``GraphFit.residual``), NaN there too; the seconds of each frame's
        k-means + fit (n,).
    """
    angles = np.full((len(clouds), 3), np.nan)
    residuals = np.full(len(clouds), np.nan)
    seconds = np.zeros(len(clouds))
    fitter.reset()
    for i, points in enumerate(clouds):
        start = time.perf_counter()
        fit = fitter.fit_cloud(points)
        if fit is not None:
            angles[i], residuals[i] = fit.angles, fit.residual
            seconds[i] = time.perf_counter() - start
        else:
            fitter.reset()
        if progress is not None:
            progress(i + 1)
    return RunFits(angles, residuals, seconds)


def _rms(residuals):
    """Robust spread of the closeness residuals: 1.4826 x their median absolute value."""
    return float(1.4826 * np.median(np.abs(np.asarray(residuals[:-1]))))


#: Points of a cloud that :func:`unexplained` looks at (evenly spaced), enough for its share.
UNEXPLAINED_POINTS = 200


def unexplained(arm, points, angles):
    """The share of a cloud (robot frame, less the base zone) farther from the posed arm's
    moving links than twice the link's tube radius: points that are not on the arm where the
    estimate puts it (a hand over the arm, a wrong fit)."""
    zone = arm.base_zone()
    return float(off_tubes(np.asarray(points), max(1, len(points) // UNEXPLAINED_POINTS),
                           moving_segments(arm, angles), arm.link_radii[SEGMENT_EDGE],
                           np.array((0.0, 0.0, 0.0) if zone is None else zone, float)))
