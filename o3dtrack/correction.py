"""Correction of the graph fit (paper section 2.2, Fig. 7): a Huber regressor on Nyström RBF features.

It learns, on the training run, the difference between the robot's logged angles and the fit's
angles, as a function of the fit's angles, and adds it back. Learnt state is plain arrays, saved as
``.npz`` (no pickle): a model file cannot run code.
"""

from __future__ import annotations

import json

import numpy as np
from sklearn.kernel_approximation import Nystroem
from sklearn.linear_model import HuberRegressor
from sklearn.metrics.pairwise import rbf_kernel

from o3dtrack.errors import O3dTrackError


class CorrectionError(O3dTrackError, ValueError):
    """A correction model is unfitted, or its file is unreadable."""


class HuberNystroem:
    """Angles in, corrected angles out: ``y = x + f(x)``, f Huber-regressed on Nyström RBF features.

    Parameters
    ----------
    n_components : int
        Nyström landmarks.
    gamma : float or None
        RBF width on standardised inputs (default 1 / n_features).
    epsilon, alpha : float
        HuberRegressor's outlier threshold and L2 penalty.
    seed : int

    Attributes
    ----------
    mean_, scale_ : ndarray, shape (d,)
    components_ : ndarray, shape (m, d)
    normalization_ : ndarray, shape (m, m)
    coef_ : ndarray, shape (3, m)
    intercept_ : ndarray, shape (3,)
    """

    def __init__(self, *, n_components=100, gamma=None, epsilon=1.35, alpha=10.0, seed=0):
        self.n_components = n_components
        self.gamma = gamma
        self.epsilon = epsilon
        self.alpha = alpha
        self.seed = seed

    def get_params(self):
        return {k: getattr(self, k) for k in ("n_components", "gamma", "epsilon", "alpha", "seed")}

    def _features(self, X):
        Z = (X - self.mean_) / self.scale_
        return rbf_kernel(Z, self.components_, gamma=self.gamma_) @ self.normalization_.T

    def fit(self, X, y):
        """Learn from fit angles ``X`` (n, 3) and true angles ``y`` (n, 3), radians."""
        X, y = _check(X), _check(y)
        if len(X) != len(y):
            raise ValueError(f"Expected as many targets as inputs, got {len(y)} and {len(X)}")
        self.mean_, self.scale_ = X.mean(axis=0), X.std(axis=0) + 1e-9
        Z = (X - self.mean_) / self.scale_
        self.gamma_ = 1.0 / X.shape[1] if self.gamma is None else float(self.gamma)
        nys = Nystroem(kernel="rbf", gamma=self.gamma_, n_components=min(self.n_components, len(X)),
                       random_state=self.seed).fit(Z)
        self.components_, self.normalization_ = nys.components_, nys.normalization_
        F = self._features(X)
        delta = y - X
        coefs, intercepts = [], []
        for j in range(y.shape[1]):
            huber = HuberRegressor(epsilon=self.epsilon, alpha=self.alpha, max_iter=500).fit(F, delta[:, j])
            coefs.append(huber.coef_)
            intercepts.append(huber.intercept_)
        self.coef_, self.intercept_ = np.array(coefs), np.array(intercepts)
        return self

    def predict(self, X):
        """Corrected angles (n, 3), radians, for fit angles ``X`` (n, 3)."""
        if not hasattr(self, "coef_"):
            raise CorrectionError("this correction is not fitted yet: call fit() or load()")
        X = _check(X)
        return X + self._features(X) @ self.coef_.T + self.intercept_

    def save(self, path):
        arrays = {k: getattr(self, k) for k in ("mean_", "scale_", "components_", "normalization_",
                                                 "coef_", "intercept_")}
        meta = {"kind": "huber_nystroem", "params": self.get_params(), "gamma_": self.gamma_}
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path):
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                model = cls(**meta["params"])
                for key in data.files:
                    if key != "meta":
                        setattr(model, key, data[key])
        except (OSError, ValueError, KeyError) as exc:
            raise CorrectionError(f"{path}: cannot read correction model ({exc})") from None
        model.gamma_ = float(meta["gamma_"])
        return model


def _check(X):
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"Expected angles of shape (n, 3), got {X.shape}")
    return X
