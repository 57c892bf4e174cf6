"""The paper's own graph method, as a baseline to measure o3dtrack's fit against.

Rodziewicz-Bielewicz and Korzeń reduce the cloud with scikit-learn's KMeans to 40 centres and lay
a graph into it whose nodes are free in 3D: the skeleton's nodes and 4 points along each edge. The
cost is the two-sided sum of minimum distances (each graph point to its nearest centre, each
centre to its nearest graph point), minimised by Powell's method, warm-started from the previous
frame's nodes. The angles are read off the fitted nodes, and the Huber/Nyström correction learned
on a training run maps them to the robot's. Here the base node P0 stays at the robot frame's
origin, which the calibration puts there; the shoulder to the tool (P1-P4) are free. The first
frame (and the first after a frame without an arm) starts where o3dtrack's coarse search over the
joint space puts it: Powell's method from anywhere else folds the free graph onto itself.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from o3dtrack.arm.model import EDGES
from o3dtrack.estimators.graphfit import GraphFitter


def angles_from_nodes(nodes):
    """(B, L, R), radians, read off skeleton nodes (5, 3): B from the heading of the shoulder
    to the wrist, L the lower arm's elevation, R the forearm's depression (as
    ``o3dtrack.arm.model`` defines them)."""
    reach = nodes[3, :2] - nodes[1, :2]
    u = np.array([*reach / max(np.linalg.norm(reach), 1e-12), 0.0])
    b = np.arctan2(u[1], u[0]) + np.pi / 2
    lower, fore = nodes[2] - nodes[1], nodes[3] - nodes[2]
    return np.array([b, np.arctan2(lower[2], lower @ u), np.arctan2(-fore[2], fore @ u)])


class PaperGraphFitter:
    """The paper's graph fit, frame after frame (see the module's description).

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    n_kmeans, n_graph : int
        Centres and points per edge (the paper's best: 40 and 4).
    seed : int
        Seeds KMeans's first initialisation.
    """

    def __init__(self, arm, *, n_kmeans=40, n_graph=4, seed=0):
        self.arm, self.n_kmeans, self.n_graph, self.seed = arm, n_kmeans, n_graph, seed
        along = np.linspace(0, 1, n_graph + 2)[1:-1]
        # graph points as weights of the nodes: the nodes, then n_graph points along each edge
        weights = [np.eye(5)]
        for i, j in EDGES:
            w = np.zeros((n_graph, 5))
            w[:, i], w[:, j] = 1 - along, along
            weights.append(w)
        self._weights = np.concatenate(weights)
        self._search = GraphFitter(arm)
        self.reset()

    def reset(self):
        """Forget the previous frame: the next fit starts from the coarse search."""
        self._nodes = None
        self._centres = None

    def centres(self, points):
        """KMeans centres of a frame's cloud, initialised with the previous frame's."""
        from sklearn.cluster import KMeans

        init = self._centres if self._centres is not None else "k-means++"
        km = KMeans(self.n_kmeans, init=init, n_init=1, random_state=self.seed).fit(points)
        self._centres = km.cluster_centers_
        return self._centres

    def _cost(self, free, centres):
        nodes = np.vstack([np.zeros(3), free.reshape(4, 3)])
        graph = self._weights @ nodes
        d = np.sqrt(((graph[:, None] - centres[None]) ** 2).sum(-1))
        return d.min(axis=1).sum() + d.min(axis=0).sum()

    def fit_centres(self, centres):
        """The angles (3,), radians, of the graph fitted to a frame's centres."""
        if self._nodes is None:
            self._nodes = self.arm.nodes_from_angles(self._search._coarse_start(centres)[0])
        result = minimize(self._cost, self._nodes[1:].ravel(), args=(centres,), method="Powell")
        self._nodes = np.vstack([np.zeros(3), result.x.reshape(4, 3)])
        return angles_from_nodes(self._nodes)


def paper_run(fitter, clouds, *, progress=None):
    """The paper's fit over consecutive clouds. Returns raw angles (n, 3), radians (NaN where a
    cloud has fewer points than twice the centres), and each frame's seconds of k-means and of
    the fit, (n, 2)."""
    angles = np.full((len(clouds), 3), np.nan)
    seconds = np.zeros((len(clouds), 2))
    fitter.reset()
    for i, points in enumerate(clouds):
        if len(points) >= 2 * fitter.n_kmeans:
            t0 = time.perf_counter()
            centres = fitter.centres(np.asarray(points, float))
            t1 = time.perf_counter()
            angles[i] = fitter.fit_centres(centres)
            seconds[i] = t1 - t0, time.perf_counter() - t1
        else:
            fitter.reset()
        if progress is not None:
            progress(i + 1)
    return angles, seconds
